"""What the writer and the reader of recordings share: the record names (and the error, from
`asmq.services.errors`)."""

from asmq.services.errors import RecordingError, RecordingWriteError  # noqa: F401

MESSAGE_ENCODING = "protobuf"
METADATA_NAME = "asmq.run"
DATASET_ATTACHMENT = "dataset.json"

