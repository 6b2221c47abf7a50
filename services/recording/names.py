"""What the writer and the reader of recordings share: the names of their records (the errors
are `asmq.services.errors.RecordingError` and `RecordingWriteError`)."""

MESSAGE_ENCODING = "protobuf"
METADATA_NAME = "asmq.run"
DATASET_ATTACHMENT = "dataset.json"

