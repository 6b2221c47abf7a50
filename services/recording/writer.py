"""Writing one segment's MCAP file: bytes in, bytes out, no re-encoding.

zstd chunks (level 3, zstd's default, or the recorder's `--zstd-level`), protobuf schemas
(each schema's data is a `FileDescriptorSet` holding `asmq_v1.proto` with its comments:
`schemas/asmq_v1.desc`, built by protoc with `--include_source_info`), one channel per
topic of `asmq.schemas.topics`, the payloads exactly as they travelled on Zenoh; log and
publish times as `times.py` says, and with `per_step` the per-step channels `/step` and
`/eval/step` besides. The run config is also
MCAP metadata (`asmq.run`) and the dataset an attachment (`dataset.json`), so a file is
self-contained. A background thread closes the chunk being filled at least every
`flush_interval` seconds, so a killed writer loses at most about that much; `close()`
writes the summary. CRC-32s: each chunk's records (mcap's default), each attachment, the
summary, and the whole data section (`DataEnd`, which mcap leaves 0 unless asked), so
that a reader (`stream.py`) finds any byte that changed in a finished file.
"""

from __future__ import annotations

import threading
import time
from importlib import resources
from pathlib import Path

import mcap.writer
import zstandard
from google.protobuf import descriptor_pb2
from isal import isal_zlib
from mcap.writer import CompressionType, Writer

from asmq.schemas import asmq_v1_pb2 as pb
from asmq.schemas.topics import BY_MCAP_TOPIC, CONFIG, EVAL_STEPS, STEPS
from asmq.services.errors import RecordingError, RecordingWriteError, UsageError
from asmq.services.recording import times
from asmq.services.recording.names import DATASET_ATTACHMENT, MESSAGE_ENCODING, METADATA_NAME

FLUSH_INTERVAL_S = 0.5
CHUNK_SIZE = 1 << 20
ZSTD_LEVEL = 3  # zstd's default: what the file sizes in docs/core-results.md were measured at
ZSTD_LEVELS = range(-7, 20)  # zstd's fast levels, then 1 (fastest normal) to 19
# At the default level, zstd's match tables (hash log 17, chain log 16: 768 kB) outgrow a
# core's L2 cache here (512 kB); at 14 and 14 (128 kB) the chunks compress ~15 % faster
# for <1 % more bytes of asm and ~2 % of asm-bootstrap (docs/core-results.md).
TABLE_LOG = 14


class _Zstd:
    """What mcap's writer calls for zstd: it compresses each chunk with
    `zstandard.compress(data)`, at zstd's default level, and takes no level itself. This
    stands in for that module, at the level the writer in hand asked for (set by
    `RecordingWriter` around its calls into mcap, on the calling thread), reusing one
    compressor per thread and level; at the default level, with `TABLE_LOG` tables."""

    def __init__(self):
        self._local = threading.local()

    def at(self, level: int) -> None:
        self._local.level = level

    def compress(self, data: bytes) -> bytes:
        level = getattr(self._local, "level", ZSTD_LEVEL)
        compressors = self._local.__dict__.setdefault("compressors", {})
        compressor = compressors.get(level)
        if compressor is None:
            compressor = compressors[level] = _compressor(level)
        return compressor.compress(data)


def _compressor(level: int) -> zstandard.ZstdCompressor:
    if level != ZSTD_LEVEL:
        return zstandard.ZstdCompressor(level=level)
    params = zstandard.ZstdCompressionParameters.from_level(level, hash_log=TABLE_LOG,
                                                            chain_log=TABLE_LOG)
    return zstandard.ZstdCompressor(compression_params=params)


_ZSTD = _Zstd()
mcap.writer.zstandard = _ZSTD  # mcap 1.6 looks it up at each chunk


class _Crc32:
    """What mcap's writer calls for its CRCs (`zlib.crc32`): the same CRC-32 from ISA-L,
    which runs at ~80 GB/s here against zlib's ~4 (zlib's took ~8 % of the recorder's CPU,
    over each chunk's uncompressed bytes). The data section's CRC runs over the bytes as
    written (compressed): fewer bytes than the chunks' own."""

    crc32 = staticmethod(isal_zlib.crc32)


mcap.writer.zlib = _Crc32  # mcap 1.6 uses it for nothing else


DESCRIPTOR_SET = "asmq_v1.desc"  # package data beside the .proto (README: Development)


def file_descriptor_set() -> bytes:
    """The schema data of every channel: a FileDescriptorSet holding asmq_v1.proto, with
    its comments when the shipped descriptor set is there (the generated module has none)."""
    try:
        return resources.files("asmq.schemas").joinpath(DESCRIPTOR_SET).read_bytes()
    except OSError:
        fds = descriptor_pb2.FileDescriptorSet()
        pb.DESCRIPTOR.CopyToProto(fds.file.add())
        return fds.SerializeToString()



class RecordingWriter:
    """One segment's MCAP file. Thread-safe; flushes a chunk at least every
    `flush_interval` seconds while messages come in."""

    def __init__(
        self,
        path: str | Path,
        run_config: pb.RunConfig | bytes,
        flush_interval: float = FLUSH_INTERVAL_S,
        chunk_size: int = CHUNK_SIZE,
        per_step: bool = False,
        zstd_level: int = ZSTD_LEVEL,
    ):
        if zstd_level not in ZSTD_LEVELS:
            raise RecordingError(f"zstd level {zstd_level} is not one of "
                                 f"{ZSTD_LEVELS.start}..{ZSTD_LEVELS.stop - 1}")
        self.per_step = per_step
        self.zstd_level = zstd_level
        if isinstance(run_config, (bytes, bytearray, memoryview)):
            config_bytes = bytes(run_config)
            config = pb.RunConfig.FromString(config_bytes)
        else:
            config = run_config
            config_bytes = config.SerializeToString()
        self.path = Path(path)
        self.config = config
        try:
            self._file = open(self.path, "xb")  # never overwrite a recording
        except FileExistsError:
            raise RecordingError(f"{self.path} already exists; refusing to overwrite it") from None
        except OSError as exc:
            raise RecordingError(f"cannot write {self.path}: {exc.strerror}") from None
        self._lock = threading.Lock()
        self.error: RecordingError | None = None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD,
                              enable_data_crcs=True)
        self._schema_data = file_descriptor_set()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._sequence: dict[str, int] = {}
        self._last_time = 0
        self._unflushed = [0, 0]  # step blocks and their steps since the last flush
        self.flushed_blocks = 0  # ... and what is on disk (handed to the OS)
        self.flushed_steps = 0
        self._dirty = False
        self._closed = False
        self._interval = flush_interval
        self._last_flush = time.monotonic()
        _ZSTD.at(zstd_level)  # before every call into mcap: it may close a chunk
        self._writer.start(profile="asmq", library=f"asmq {config.asmq_version}".strip())
        now = time.time_ns()
        self._writer.add_metadata(
            METADATA_NAME,
            {
                "run_id": config.run_id,
                "segment": str(config.segment),
                "start_episode": str(config.start_episode),
                "start_seq": str(config.start_seq),
                "greedy_every": str(config.greedy_every),
                "asmq_version": config.asmq_version,
                "created_unix_ns": str(config.created_unix_ns),
                "config_json": config.config_json,
            },
        )
        self._writer.add_attachment(
            create_time=config.created_unix_ns or now,
            log_time=now,
            name=DATASET_ATTACHMENT,
            media_type="application/json",
            data=config.dataset_json.encode(),
        )
        # The config travels as the first message too, exactly as it was received.
        self._write_locked(CONFIG.mcap_topic, config_bytes,
                           times.log_time(CONFIG.mcap_topic, config_bytes, now), now)
        self._writer.flush()
        self._dirty = False
        self._stop = threading.Event()
        self._flusher = threading.Thread(
            target=self._flush_loop, args=(flush_interval,), name="mcap-flush", daemon=True
        )
        self._flusher.start()

    def _channel(self, topic: str) -> int:
        channel = self._channels.get(topic)
        if channel is None:
            if topic in times.PER_STEP_TOPICS:
                name = times.PER_STEP_TOPICS[topic].DESCRIPTOR.full_name
            elif topic not in BY_MCAP_TOPIC:
                raise ValueError(
                    f"unknown topic {topic!r}; expected one of {', '.join(BY_MCAP_TOPIC)}"
                )
            else:
                name = BY_MCAP_TOPIC[topic].message.DESCRIPTOR.full_name
            schema = self._schemas.get(name)
            if schema is None:
                schema = self._writer.register_schema(name, MESSAGE_ENCODING, self._schema_data)
                self._schemas[name] = schema
            channel = self._writer.register_channel(topic, MESSAGE_ENCODING, schema)
            self._channels[topic] = channel
            self._sequence[topic] = 0
        return channel

    def _write_locked(self, topic: str, payload: bytes, log_time: int,
                      publish_time: int) -> None:
        channel = self._channel(topic)
        seq = self._sequence[topic]
        self._sequence[topic] = seq + 1
        _ZSTD.at(self.zstd_level)
        self._writer.add_message(channel, log_time=int(log_time), data=payload,
                                 publish_time=int(publish_time), sequence=seq & 0xFFFFFFFF)
        self._dirty = True

    def write(self, topic: str, payload: bytes, receive_ns: int | None = None,
              publish_time_ns: int | None = None, steps: int = 0,
              log_time_ns: int | None = None) -> None:
        """Append one message to `topic` (e.g. "/steps"), the payload as it came:
        `receive_ns` when it arrived, `publish_time_ns` when its sender sent it (the
        sample's timestamp); the log time comes from the message (`times.log_time`), or is
        `log_time_ns` when the caller has read it already (a checked block's
        `last_unix_ns`: no second parse of a large message). A step block names its
        `steps`, so `flushed_steps` counts what is on disk."""
        payload = bytes(payload)
        extra = ()
        if self.per_step and topic == STEPS.mcap_topic:
            extra = [(times.STEP, t, m) for t, m in times.step_messages(payload)]
        elif self.per_step and topic == EVAL_STEPS.mcap_topic:
            extra = [(times.EVAL_STEP, t, m) for t, m in times.eval_step_messages(payload)]
        with self._lock:
            if self._closed:
                raise RecordingError(f"{self.path} is closed")
            try:
                received = time.time_ns() if receive_ns is None else int(receive_ns)
                # receive times never go backwards (the wall clock can): fallbacks stay sorted
                received = max(received, self._last_time)
                self._last_time = received
                sent = received if publish_time_ns is None else int(publish_time_ns)
                logged = log_time_ns if log_time_ns else times.log_time(topic, payload, received)
                self._write_locked(topic, payload, logged, sent)
                for step_topic, t, message in extra:
                    self._write_locked(step_topic, message, t, sent)
            except OSError as exc:
                raise self._failed(exc) from None
            if steps:
                self._unflushed[0] += 1
                self._unflushed[1] += steps
            # Under steady traffic the writer flushes here; the thread covers quiet times.
            if time.monotonic() - self._last_flush >= self._interval:
                self._flush_locked()

    def _failed(self, exc: OSError) -> RecordingError:
        """The disk said no (ENOSPC, EIO): remember it; the file ends at the last chunk."""
        self.error = RecordingWriteError(f"cannot write {self.path}: {exc.strerror or exc}")
        return self.error

    def _flushed(self) -> None:
        self.flushed_blocks += self._unflushed[0]
        self.flushed_steps += self._unflushed[1]
        self._unflushed = [0, 0]

    def _flush_locked(self) -> None:
        if not self._closed and self._dirty and self.error is None:
            try:
                _ZSTD.at(self.zstd_level)
                self._writer.flush()
            except OSError as exc:
                raise self._failed(exc) from None
            self._dirty = False
            self._flushed()
        self._last_flush = time.monotonic()

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        """One MCAP metadata record (e.g. `asmq.rejected`: the messages dropped unread)."""
        with self._lock:
            if self._closed:
                raise RecordingError(f"{self.path} is closed")
            _ZSTD.at(self.zstd_level)
            self._writer.add_metadata(name, data)
            self._dirty = True

    def flush(self) -> None:
        """Close the chunk being filled and hand it to the OS."""
        with self._lock:
            self._flush_locked()

    def _flush_loop(self, interval: float) -> None:
        while not self._stop.wait(interval):
            try:
                self.flush()
            except RecordingError:
                return  # kept in self.error; the writer's owner reports it

    def close(self) -> None:
        """Finish the file: last chunk, indexes and summary."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        self._stop.set()
        if self._flusher is not threading.current_thread():
            self._flusher.join()
        try:
            if self.error is None:
                _ZSTD.at(self.zstd_level)
                self._writer.finish()
                self._flushed()
            self._file.close()
        except OSError as exc:
            try:
                self._file.close()
            except OSError:
                pass
            raise self._failed(exc) from None

    @property
    def closed(self) -> bool:
        return self._closed

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def check_zstd_level(level: int) -> int:
    """`--zstd-level`, or one line saying the range."""
    if level not in ZSTD_LEVELS:
        raise UsageError(f"--zstd-level must be {ZSTD_LEVELS.start}..{ZSTD_LEVELS.stop - 1} "
                         f"(negative: zstd's fast levels), got {level}")
    return level


def add_zstd_flag(p) -> None:
    p.add_argument("--zstd-level", type=int, default=ZSTD_LEVEL, metavar="N",
                   help=f"zstd level of the file's chunks (default {ZSTD_LEVEL}; 1 compresses "
                   "~20%% faster for ~4%% more bytes of asm step blocks, docs/core-results.md)")
