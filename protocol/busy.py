"""Busy replies: the text an ingest query's error reply carries when the cloud cannot take a chunk
now (protocol/README.md, "Busy replies"). Not a message: plain UTF-8, `busy` or `busy: <reason>`.

    req.reply_error(busy(STORAGE_FULL))        # the cloud
    busy_reason(reply.payload)                 # the edge: None (not busy), '' (plain busy) or the reason
"""
BUSY = b"busy"                     # reply_err payload when a service queue is full: retry later
# Whatever follows `busy`, the querier treats the reply as busy: the work was not done, it may be
# retried unchanged.
STORAGE_FULL = "storage full"      # the cloud's disk is below cloud.min_free_bytes, or a write hit ENOSPC
MAX_BUSY_REASON = 200              # characters of a reason on the wire (longer ones are cut)


def busy(reason: str = "") -> bytes:
    """The payload of a busy reply: `busy`, or `busy: <reason>` (one line, UTF-8, cut to MAX_BUSY_REASON)."""
    reason = " ".join(reason.split())[:MAX_BUSY_REASON]
    return BUSY + b": " + reason.encode() if reason else BUSY


def busy_reason(payload: bytes) -> str | None:
    """None if `payload` is not a busy reply; else its reason ('' for a plain `busy`)."""
    if not payload.startswith(BUSY):
        return None
    return payload[len(BUSY):].decode("utf-8", "replace").lstrip(":").strip()
