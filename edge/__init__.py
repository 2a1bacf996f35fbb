"""edge layer: one edge device of Algorithm 1. `from selfdreamer.edge import Edge` (edge/api.py)
drives it from Python; the modules import lazily, so `selfdreamer.edge.outbox` loads no torch."""


def __getattr__(name):
    if name == "Edge":
        from .api import Edge
        return Edge
    raise AttributeError(f"module 'selfdreamer.edge' has no attribute {name!r}")


__all__ = ["Edge"]
