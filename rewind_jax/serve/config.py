"""The reward server's settings (``ServeConfig``: batching and limits) and its one error (``ApiError``: an
HTTP status and the message the client gets)."""

import dataclasses


@dataclasses.dataclass(frozen=True)
class ServeConfig:
    """Batching and limits of the reward server."""

    max_batch: int = 64
    """Model rows (clips) per device call."""
    max_wait_ms: float = 0.0
    """How long a call waits for more rows after the first before it starts. 0: it takes what is waiting
    when the device is free (the requests that arrive during a call form the next one)."""
    batching: bool = True
    """Gather concurrent requests into one call; False: one call per request."""
    max_body_bytes: int = 32 << 20
    """Largest request body."""
    max_frames: int = 4096
    """Most frames in one request."""
    max_queue_rows: int = 1 << 16
    """Rows waiting before new requests get 503."""
    body_timeout_s: float = 30.0
    """Longest wait for the next part of a request body before the request gets 408 (a stalled client)."""
    warmup: bool = True
    """Compile every batch size at start-up (else the first call of each size compiles)."""


class ApiError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status, self.message = status, message
