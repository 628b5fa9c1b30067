"""The sequence store: one MCAP file (Foxglove protobuf schemas) plus a JSON manifest per sequence.

Layout of a store folder::

    sequence.mcap    every frame's images, calibration and ground truth, chunked + indexed
    manifest.json    schema version, SequenceInfo, source fingerprint, per-frame table,
                     topics and encodings, mcap size and sha256

Modules: :mod:`.schema` (file names, topics, the meta schema, StoreConfig, EncodedImage,
helpers shared by writer and reader), :mod:`.writer` (write_store), :mod:`.reader`
(SequenceStore, decoding), :mod:`.check` (check_store).
"""

from gsffkit.io.store.check import StoreCheck, check_store
from gsffkit.io.store.reader import SequenceStore, open_store
from gsffkit.io.store.schema import (
    MANIFEST_NAME,
    MCAP_NAME,
    TOPIC_CALIB,
    TOPIC_COLOR,
    TOPIC_DEPTH,
    TOPIC_LABELS,
    TOPIC_META,
    TOPIC_POSE,
    TOPIC_TF,
    EncodedImage,
    StoreConfig,
)
from gsffkit.io.store.writer import write_store

__all__ = [
    "MANIFEST_NAME", "MCAP_NAME", "TOPIC_CALIB", "TOPIC_COLOR", "TOPIC_DEPTH", "TOPIC_LABELS",
    "TOPIC_META", "TOPIC_POSE", "TOPIC_TF", "EncodedImage", "SequenceStore", "StoreCheck", "StoreConfig",
    "check_store", "open_store", "write_store",
]
