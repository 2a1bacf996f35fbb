"""The one error type of the wire protocol.

Everything that refuses input -- encode() given an invalid message, decode() given bytes that are
not a valid message, keys given a bad id -- raises ProtocolError. It subclasses ValueError, so a
caller that already handles bad values keeps working. The message always names the offending field
(or envelope part) and shows the offending value, e.g.
    ProtocolError: EpisodeChunk.rewards[17]: nan is not finite
"""


class ProtocolError(ValueError):
    """Invalid message, invalid bytes or invalid key-expression part. ``field`` names what was wrong."""

    def __init__(self, field: str, problem: str):
        self.field = field
        self.problem = problem
        super().__init__(f"{field}: {problem}")


def short(value, limit: int = 80) -> str:
    """repr() cut to ``limit`` characters, so an error never echoes a megabyte of attacker bytes."""
    text = repr(value)
    return text if len(text) <= limit else text[: limit - 3] + "..."
