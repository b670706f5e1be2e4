"""Normal estimators behind one protocol: ``estimate(points (N,3), query (Q,) | None) -> (Q,3)``.

``models`` never imports ``pipeline`` composition; stages call into models.
"""
