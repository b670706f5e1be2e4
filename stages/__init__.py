"""Stage families: load, corrupt, normals, orient, denoise, reconstruct, score.

Each module holds pure array functions and the thin Stage dataclasses that call them.
"""
