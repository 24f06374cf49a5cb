"""The renderer's exceptions that callers catch by type."""

from __future__ import annotations


class RenderAborted(Exception):
    """The render stopped because its `should_abort` callback asked it to (job cancelled, worker stopping).

    Not a failure: the caller re-queues or drops the work; it is never recorded as an error.
    """
