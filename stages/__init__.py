"""Stage families: load, corrupt, normals, orient, denoise, reconstruct, score.

Each stage is a thin frozen dataclass over a provider (``cmgpipe.models``) or a pure array function
(``cmgpipe.geometry``).
"""
