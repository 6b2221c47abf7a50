"""What the writer and the reader of recordings share: the error and the record names."""

MESSAGE_ENCODING = "protobuf"
METADATA_NAME = "asmq.run"
DATASET_ATTACHMENT = "dataset.json"


class RecordingError(ValueError):
    """A recording that cannot be read or written, worded as one line for the user."""
