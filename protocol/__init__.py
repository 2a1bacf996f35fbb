"""The wire contract between edges and the cloud: message types, their codec, key expressions.

    from selfdreamer.protocol import EpisodeChunk, encode, decode, ProtocolError, keys
    data = encode(chunk)                      # validates, then bytes; len(data) is the wire size
    chunk = decode(data, expect=EpisodeChunk) # raises ProtocolError, and only that, on bad input

    signed = Signer(signing_key).sign(encode(weights))   # PolicyWeights / PolicyDelta only (signing.py)
    Verifier(verify_key).verify(signed)                   # ProtocolError "signature" unless it holds

protocol/README.md documents the bytes exactly. No torch here; zenoh only in transport.py.
"""
from . import keys
from .codec import decode, encode
from .errors import ProtocolError
from .messages import (Ack, CloudStats, EdgeStats, EpisodeChunk, EvalRequest, EvalResult, PolicyDelta,
                       PolicyWeights, WeightsQuery)
from .signing import Signer, Verifier

__all__ = ["EpisodeChunk", "PolicyWeights", "PolicyDelta", "WeightsQuery", "Ack", "EdgeStats", "CloudStats",
           "EvalRequest", "EvalResult", "encode", "decode", "ProtocolError", "keys", "Signer", "Verifier"]
