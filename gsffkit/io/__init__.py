"""Stage 1: dataset readers -> the canonical sequence store.

Readers (one module per format) implement :class:`gsffkit.structures.FrameSource`;
:func:`open_source` detects the format and :func:`resolve_dataset_spec` maps names such as
``tum/fr1_desk`` to folders. :mod:`gsffkit.io.store` writes and serves the MCAP store.
"""

from gsffkit.io.sources import (
    detect_format,
    fingerprint,
    known_formats,
    open_source,
    register_format,
    resolve_dataset_spec,
)

__all__ = ["detect_format", "fingerprint", "known_formats", "open_source", "register_format",
           "resolve_dataset_spec"]
