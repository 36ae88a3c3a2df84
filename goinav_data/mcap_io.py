"""One physical episode as one MCAP file with Foxglove well-known schemas.

Any MCAP reader and Foxglove open an episode (protobuf messages: the camera, the goal image, the
agent pose, transforms, actions, the map prior and each map variant's local query). Frame k has
``log_time = k * 0.4 s`` on the simulated clock and nothing depends on the wall clock or the host,
so the same episode gives the same bytes anywhere; an ``episode`` metadata record describes it.
Chunks are uncompressed, so each payload sits at a fixed byte range: :func:`scan_episode` finds the
ranges (checking every CRC and record bound, as ``goinav validate`` needs) and loaders read them
with ``read_payload``, no MCAP or protobuf parsing.

The topic table and the frames: docs/data.md, section "MCAP episodes"; why uncompressed chunks:
docs/facts.md, section "MCAP from Python".
"""

from __future__ import annotations

import io
import json
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory, timestamp_pb2
from mcap.writer import CompressionType, IndexType, Writer
from mcap_protobuf.schema import register_schema

# zlib's CRC-32 (the polynomial MCAP uses), about 4x faster with PCLMULQDQ/VPCLMULQDQ: the loaders'
# integrity check walks every chunk of every file (docs/data.md, "Integrity on every read").
# tests/test_mcap_io.py checks it against zlib.crc32.
from zlib_ng.zlib_ng import crc32

from goinav_sim import constants as C

FORMAT_VERSION = "1.0.0"
"""Semver of the dataset format (episode files, indexes, manifest). Readers accept the same major."""

BLOCK_NS = int(round(C.BLOCK_SECONDS * 1e9))  # 0.4 s per action block (A.1.1)
PROFILE = "goinav"
LIBRARY = f"goinav-episode/{FORMAT_VERSION}"

TOPIC_RGB = "/camera/rgb"
TOPIC_GOAL = "/goal/rgb"
TOPIC_POSE = "/agent/pose"
TOPIC_TF = "/tf"
TOPIC_ACTION = "/action"
TOPIC_MAP = "/prior/map"
LOCAL_PREFIX = "/prior/local/"
POINT_FIELDS = ("x", "y", "z", "walkable", "deformable")
POINT_STRIDE = 4 * len(POINT_FIELDS)
DISPLAY_VOXEL = 0.1  # metres: the stored static map is one point per 0.1 m voxel of the exact prior

_COMPRESSION = {"none": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
_MAGIC = b"\x89MCAP0\r\n"


class EpisodeFormatError(ValueError):
    """An episode file that is not what this format promises; the message says what and where."""


# ------------------------------------------------------------------------------------ goinav.Action


def _action_class():
    """The ``goinav.Action`` protobuf message, built from a descriptor (no generated code to ship)."""
    pool = descriptor_pool.Default()
    try:
        return message_factory.GetMessageClass(pool.FindMessageTypeByName("goinav.Action"))
    except KeyError:
        pass
    F = descriptor_pb2.FieldDescriptorProto
    fdp = descriptor_pb2.FileDescriptorProto(
        name="goinav/Action.proto",
        package="goinav",
        syntax="proto3",
        dependency=["google/protobuf/timestamp.proto"],
    )
    msg = fdp.message_type.add(name="Action")
    for name, number, ftype, type_name in (
        ("timestamp", 1, F.TYPE_MESSAGE, ".google.protobuf.Timestamp"),
        ("block", 2, F.TYPE_UINT32, None),
        ("dx", 3, F.TYPE_DOUBLE, None),  # metres, world frame (docs/contracts.md)
        ("dz", 4, F.TYPE_DOUBLE, None),
        ("clipped", 5, F.TYPE_BOOL, None),  # projected onto the 0.4 m disk
        ("collided", 6, F.TYPE_BOOL, None),  # contact during the block
    ):
        f = msg.field.add(name=name, number=number, type=ftype, label=F.LABEL_OPTIONAL)
        if type_name:
            f.type_name = type_name
    pool.Add(fdp)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName("goinav.Action"))


Action = _action_class()


# ------------------------------------------------------------------------------------------- episode


@dataclass
class EpisodeData:
    """A physical episode in memory: F = T + 1 frames around T action blocks.

    ``meta`` is JSON-able (ids, job, maps, versions); ``local_priors`` maps a map-variant name to its
    (F, 1024, 5) float32 local queries; ``static_prior`` is the base map's display subsample.
    """

    meta: dict[str, Any]
    rgb: np.ndarray
    goal_rgb: np.ndarray
    positions: np.ndarray
    actions: np.ndarray
    collided: np.ndarray
    clipped: np.ndarray
    local_priors: dict[str, np.ndarray]
    static_prior: np.ndarray

    @property
    def n_steps(self) -> int:
        return int(len(self.actions))

    def check(self) -> None:
        """Shapes, dtypes and finiteness (before anything is written)."""
        f = len(self.positions)
        if (
            self.rgb.dtype != np.uint8
            or self.rgb.ndim != 4
            or self.rgb.shape[0] != f
            or self.rgb.shape[3] != 3
        ):
            raise ValueError(
                f"rgb must be uint8 (F, H, W, 3) with F = {f}, got {self.rgb.dtype} {self.rgb.shape}"
            )
        if self.goal_rgb.shape != self.rgb.shape[1:] or self.goal_rgb.dtype != np.uint8:
            raise ValueError("goal_rgb must be uint8 with the frames' shape")
        if self.positions.shape != (f, 2) or self.actions.shape != (f - 1, 2):
            raise ValueError(
                f"positions (F, 2) and actions (F-1, 2) expected, got {self.positions.shape}, {self.actions.shape}"
            )
        if self.collided.shape != (f - 1,) or self.clipped.shape != (f - 1,):
            raise ValueError("collided and clipped need one entry per action")
        if not (np.isfinite(self.positions).all() and np.isfinite(self.actions).all()):
            raise ValueError("positions and actions must be finite")
        if not self.local_priors:
            raise ValueError("an episode needs at least one map variant's local priors")
        for name, q in self.local_priors.items():
            if "/" in name or not name:
                raise ValueError(f"bad map variant name {name!r}")
            if q.shape != (f, C.PRIOR_QUERY_POINTS, 5) or q.dtype != np.float32:
                raise ValueError(
                    f"local prior {name!r} must be float32 (F, 1024, 5), got {q.dtype} {q.shape}"
                )


def display_prior(points: np.ndarray, voxel: float = DISPLAY_VOXEL) -> np.ndarray:
    """First point (in prior row order) of every ``voxel``-metre cell: a light, deterministic view of the
    static prior for Foxglove. The exact prior is ``goinav_sim.prior.build_prior(map_boxes)`` of the
    ``maps`` stored in the episode record."""
    pts = np.asarray(points, dtype=np.float32)
    if len(pts) == 0:
        return pts.reshape(0, len(POINT_FIELDS))
    cells = np.floor(pts[:, :3].astype(np.float64) / voxel).astype(np.int64)
    cells -= cells.min(axis=0)
    span = cells.max(axis=0) + 1
    keys = (cells[:, 0] * span[1] + cells[:, 1]) * span[2] + cells[:, 2]  # one int64 per cell: a 1-D unique
    _, first = np.unique(keys, return_index=True)
    return pts[np.sort(first)]


def _ts(t_ns: int) -> timestamp_pb2.Timestamp:
    return timestamp_pb2.Timestamp(seconds=t_ns // 1_000_000_000, nanos=t_ns % 1_000_000_000)


def _fields() -> list[PackedElementField]:
    return [
        PackedElementField(name=n, offset=4 * i, type=PackedElementField.FLOAT32)
        for i, n in enumerate(POINT_FIELDS)
    ]


def _cloud(points: np.ndarray, t_ns: int, frame: str) -> PointCloud:
    data = np.ascontiguousarray(points, dtype="<f4").tobytes()
    return PointCloud(
        timestamp=_ts(t_ns),
        frame_id=frame,
        pose=Pose(position=Vector3(), orientation=Quaternion(w=1.0)),
        point_stride=POINT_STRIDE,
        fields=_fields(),
        data=data,
    )


def _image(rgb: np.ndarray, t_ns: int, encoding: str, png_level: int, frame: str = "camera"):
    if encoding == "raw":
        h, w, _ = rgb.shape
        return RawImage(
            timestamp=_ts(t_ns),
            frame_id=frame,
            width=w,
            height=h,
            encoding="rgb8",
            step=3 * w,
            data=rgb.tobytes(),
        )
    from PIL import Image

    buf = io.BytesIO()
    # Pillow writes no time or text chunks unless asked: the PNG bytes are a function of the pixels.
    Image.fromarray(rgb, "RGB").save(buf, format="PNG", compress_level=png_level)
    return CompressedImage(timestamp=_ts(t_ns), frame_id=frame, format="png", data=buf.getvalue())


def _tf(parent: str, child: str, t_ns: int, xyz=(0.0, 0.0, 0.0), quat=(0.0, 0.0, 0.0, 1.0)) -> FrameTransform:
    return FrameTransform(
        timestamp=_ts(t_ns),
        parent_frame_id=parent,
        child_frame_id=child,
        translation=Vector3(x=xyz[0], y=xyz[1], z=xyz[2]),
        rotation=Quaternion(x=quat[0], y=quat[1], z=quat[2], w=quat[3]),
    )


# y-up world into a z-up viewer frame: +90 degrees about x maps +y to +z.
_VIEW_FROM_WORLD = (float(np.sin(np.pi / 4)), 0.0, 0.0, float(np.cos(np.pi / 4)))


def encode_episode(
    ep: EpisodeData,
    image_encoding: str = "raw",
    png_compress_level: int = 1,
    chunk_size: int = 262144,
    chunk_compression: str = "none",
) -> bytes:
    """The MCAP bytes of an episode (deterministic: same data and options give the same bytes)."""
    ep.check()
    out = io.BytesIO()
    w = Writer(
        out,
        chunk_size=chunk_size,
        compression=_COMPRESSION[chunk_compression],
        index_types=IndexType.ALL,
        enable_crcs=True,
        enable_data_crcs=True,
    )
    w.start(profile=PROFILE, library=LIBRARY)
    channels: dict[str, int] = {}

    def put(topic: str, message: Any, t_ns: int, seq: int) -> None:
        if topic not in channels:
            schema_id = register_schema(w, type(message))
            channels[topic] = w.register_channel(
                topic=topic, message_encoding="protobuf", schema_id=schema_id
            )
        w.add_message(
            channel_id=channels[topic],
            log_time=t_ns,
            publish_time=t_ns,
            sequence=seq,
            data=message.SerializeToString(deterministic=True),
        )

    meta = {
        k: (v if isinstance(v, str) else json.dumps(v, sort_keys=True)) for k, v in sorted(ep.meta.items())
    }
    w.add_metadata("episode", meta)
    variants = sorted(ep.local_priors)
    put(TOPIC_MAP, _cloud(ep.static_prior, 0, "world"), 0, 0)
    put(TOPIC_GOAL, _image(ep.goal_rgb, 0, image_encoding, png_compress_level, "goal_camera"), 0, 0)
    put(TOPIC_TF, FrameTransforms(transforms=[_tf("view", "world", 0, quat=_VIEW_FROM_WORLD)]), 0, 0)
    for k in range(len(ep.positions)):
        t = k * BLOCK_NS
        x, z = (float(v) for v in ep.positions[k])
        put(TOPIC_TF, FrameTransforms(transforms=[_tf("world", "agent", t, (x, 0.0, z))]), t, k + 1)
        put(TOPIC_POSE, PoseInFrame(timestamp=_ts(t), frame_id="world", pose=Pose(
            position=Vector3(x=x, y=0.0, z=z), orientation=Quaternion(w=1.0))), t, k)  # fmt: skip
        if k < ep.n_steps:
            put(TOPIC_ACTION, Action(timestamp=_ts(t), block=k, dx=float(ep.actions[k, 0]), dz=float(ep.actions[k, 1]),
                                     clipped=bool(ep.clipped[k]), collided=bool(ep.collided[k])), t, k)  # fmt: skip
        for v in variants:
            put(LOCAL_PREFIX + v, _cloud(ep.local_priors[v][k], t, "agent"), t, k)
        put(TOPIC_RGB, _image(ep.rgb[k], t, image_encoding, png_compress_level), t, k)
    w.finish()
    return out.getvalue()


# ------------------------------------------------------------------------------------ record walker


@dataclass
class McapMessage:
    channel_id: int
    sequence: int
    log_time: int
    offset: int  # absolute file offset of the message's data (-1 inside compressed chunks)
    data: bytes


@dataclass
class McapScan:
    """What :func:`scan_mcap` found: channels, schemas, metadata and messages in file order."""

    profile: str = ""
    library: str = ""
    schemas: dict[int, str] = field(default_factory=dict)
    channels: dict[int, tuple[str, int, str]] = field(default_factory=dict)  # id -> (topic, schema, enc)
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    messages: list[McapMessage] = field(default_factory=list)
    compressed: bool = False
    summary_counts: dict[int, int] = field(default_factory=dict)
    data_end: tuple[int, int] | None = None  # (offset of the DataEnd record, its data-section CRC)

    def topic_of(self, m: McapMessage) -> str:
        return self.channels[m.channel_id][0]

    def by_topic(self, topic: str) -> list[McapMessage]:
        ids = {cid for cid, (t, _, _) in self.channels.items() if t == topic}
        return [m for m in self.messages if m.channel_id in ids]


class _Buf:
    def __init__(self, data: bytes | memoryview, base: int, where: str):
        self.data, self.pos, self.base, self.where = data, 0, base, where

    def need(self, n: int) -> None:
        if n < 0 or self.pos + n > len(self.data):
            raise EpisodeFormatError(f"{self.where}: record runs past its end at byte {self.base + self.pos}")

    def u(self, fmt: str) -> int:
        n = struct.calcsize(fmt)
        self.need(n)
        (v,) = struct.unpack_from("<" + fmt, self.data, self.pos)
        self.pos += n
        return v

    def raw(self, n: int) -> bytes:
        self.need(n)
        v = bytes(self.data[self.pos : self.pos + n])
        self.pos += n
        return v

    def string(self) -> str:
        try:
            return self.raw(self.u("I")).decode("utf-8")
        except UnicodeDecodeError:
            raise EpisodeFormatError(
                f"{self.where}: string is not UTF-8 at byte {self.base + self.pos}"
            ) from None

    def str_map(self) -> dict[str, str]:
        end = self.u("I")
        self.need(end)
        stop = self.pos + end
        out = {}
        while self.pos < stop:
            k = self.string()
            out[k] = self.string()
        if self.pos != stop:
            raise EpisodeFormatError(f"{self.where}: map overruns its length")
        return out


def _walk(scan: McapScan, data: memoryview, base: int, where: str, top: bool) -> int | None:
    """Walk the records in ``data`` (file offset ``base``); returns the Footer's offset at top level."""
    b = _Buf(data, base, where)
    while b.pos < len(data):
        rec_start = b.pos
        op = b.u("B")
        length = b.u("Q")
        b.need(length)
        body = data[b.pos : b.pos + length]
        rb = _Buf(body, base + b.pos, where)
        if op == 0x01:  # Header
            scan.profile, scan.library = rb.string(), rb.string()
        elif op == 0x03:  # Schema
            sid = rb.u("H")
            scan.schemas[sid] = rb.string()
        elif op == 0x04:  # Channel
            cid, sid = rb.u("H"), rb.u("H")
            topic, enc = rb.string(), rb.string()
            scan.channels[cid] = (topic, sid, enc)
        elif op == 0x05:  # Message
            cid, seq, log_time, _pub = rb.u("H"), rb.u("I"), rb.u("Q"), rb.u("Q")
            payload = bytes(body[rb.pos :])
            scan.messages.append(
                McapMessage(cid, seq, log_time, base + b.pos + rb.pos if base >= 0 else -1, payload)
            )
        elif op == 0x06 and top:  # Chunk
            rb.u("Q"), rb.u("Q")
            size, crc = rb.u("Q"), rb.u("I")
            compression = rb.string()
            n = rb.u("Q")
            inner_base = base + b.pos + rb.pos
            inner = rb.raw(n)
            if compression:
                scan.compressed = True
                inner = _decompress(compression, inner, size, where)
                inner_base = -(10**18)  # offsets inside compressed chunks are meaningless
            if len(inner) != size:
                raise EpisodeFormatError(f"{where}: chunk at byte {base + rec_start} has the wrong size")
            if crc and crc32(inner) != crc:
                raise EpisodeFormatError(f"{where}: chunk at byte {base + rec_start} fails its CRC")
            _walk(scan, memoryview(inner), inner_base, where, top=False)
        elif op == 0x0C:  # Metadata
            name = rb.string()
            scan.metadata[name] = rb.str_map()
        elif op == 0x0B:  # Statistics
            rb.u("Q"), rb.u("H"), rb.u("I"), rb.u("I"), rb.u("I"), rb.u("I"), rb.u("Q"), rb.u("Q")
            end = rb.u("I")
            stop = rb.pos + end
            while rb.pos < stop:
                cid = rb.u("H")
                scan.summary_counts[cid] = rb.u("Q")
        elif op == 0x0F and top:  # DataEnd
            scan.data_end = (base + rec_start, rb.u("I"))
        elif op == 0x02 and top:  # Footer
            return base + rec_start
        b.pos += length
    return None


def _decompress(compression: str, data: bytes, size: int, where: str) -> bytes:
    try:
        if compression == "lz4":
            import lz4.frame

            return lz4.frame.decompress(data)
        if compression == "zstd":
            import zstandard

            return zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    except Exception as e:  # corrupt compressed data surfaces as many exception types
        raise EpisodeFormatError(f"{where}: cannot decompress a {compression} chunk: {e}") from None
    raise EpisodeFormatError(f"{where}: unknown chunk compression {compression!r}")


def scan_mcap(data: bytes, where: str = "<mcap>") -> McapScan:
    """Walk an MCAP file's records, checking magic, record bounds, chunk, data and summary CRCs."""
    if len(data) < 2 * len(_MAGIC) + 9 + 20 or data[:8] != _MAGIC:
        raise EpisodeFormatError(f"{where}: not an MCAP file (bad leading magic or too short)")
    if data[-8:] != _MAGIC:
        raise EpisodeFormatError(f"{where}: truncated MCAP file (no trailing magic)")
    scan = McapScan()
    mv = memoryview(data)
    footer_at = _walk(scan, mv[8:-8], 8, where, top=True)
    if footer_at is None or footer_at + 9 + 20 != len(data) - 8:
        raise EpisodeFormatError(f"{where}: footer missing or not at the end")
    if scan.data_end is None:
        raise EpisodeFormatError(f"{where}: no DataEnd record")
    end_at, data_crc = scan.data_end
    if data_crc and crc32(mv[:end_at]) != data_crc:
        raise EpisodeFormatError(f"{where}: data section fails its CRC")
    summary_start, _offset_start, summary_crc = struct.unpack_from("<QQI", data, footer_at + 9)
    if summary_crc and crc32(mv[summary_start : footer_at + 9 + 16]) != summary_crc:
        raise EpisodeFormatError(f"{where}: summary section fails its CRC")
    return scan


def check_mcap_crcs(data: bytes | memoryview, where: str = "<mcap>") -> None:
    """The loaders' integrity check of a whole MCAP file: magic, top-level record bounds and the
    chunk and summary CRCs, without parsing a message (:func:`scan_mcap` does all that and more, at
    several times the cost). Every payload a loader reads sits in a chunk; the data-section CRC would
    cover those bytes a second time, so it is left to ``goinav validate`` (and the loaders' sha256
    covers the whole file). Raises :class:`EpisodeFormatError` naming ``where``."""
    mv = memoryview(data)
    n = len(mv)
    if n < 2 * len(_MAGIC) + 9 + 20 or mv[:8] != _MAGIC:
        raise EpisodeFormatError(f"{where}: not an MCAP file (bad leading magic or too short)")
    if mv[-8:] != _MAGIC:
        raise EpisodeFormatError(f"{where}: truncated MCAP file (no trailing magic)")
    pos, end, data_end, footer_at = 8, n - 8, None, None
    while pos < end:
        if pos + 9 > end:
            raise EpisodeFormatError(f"{where}: record runs past its end at byte {pos}")
        op, length = struct.unpack_from("<BQ", mv, pos)
        body = pos + 9
        if length > end - body:
            raise EpisodeFormatError(f"{where}: record runs past its end at byte {pos}")
        if op == 0x06:  # Chunk: start, end, uncompressed size, CRC, compression, records
            if length < 36:
                raise EpisodeFormatError(f"{where}: chunk at byte {pos} is too short")
            size, crc, clen = struct.unpack_from("<QII", mv, body + 16)
            rec_len_at = body + 32 + clen
            if rec_len_at + 8 > body + length:
                raise EpisodeFormatError(f"{where}: chunk at byte {pos} runs past its end")
            (rlen,) = struct.unpack_from("<Q", mv, rec_len_at)
            records = mv[rec_len_at + 8 : rec_len_at + 8 + rlen]
            if rec_len_at + 8 + rlen > body + length:
                raise EpisodeFormatError(f"{where}: chunk at byte {pos} runs past its end")
            compression = bytes(mv[body + 32 : body + 32 + clen]).decode("utf-8", "replace")
            inner = _decompress(compression, bytes(records), size, where) if compression else records
            if len(inner) != size:
                raise EpisodeFormatError(f"{where}: chunk at byte {pos} has the wrong size")
            if crc and crc32(inner) != crc:
                raise EpisodeFormatError(f"{where}: chunk at byte {pos} fails its CRC")
        elif op == 0x0F:  # DataEnd
            data_end = pos
        elif op == 0x02:  # Footer
            footer_at = pos
            break
        pos = body + length
    if footer_at is None or footer_at + 9 + 20 != n - 8:
        raise EpisodeFormatError(f"{where}: footer missing or not at the end")
    if data_end is None:
        raise EpisodeFormatError(f"{where}: no DataEnd record")
    summary_start, _offset_start, summary_crc = struct.unpack_from("<QQI", mv, footer_at + 9)
    if summary_crc and (
        summary_start > footer_at or crc32(mv[summary_start : footer_at + 9 + 16]) != summary_crc
    ):
        raise EpisodeFormatError(f"{where}: summary section fails its CRC")


# ------------------------------------------------------------------------------------------ reading


def _bytes_field_offset(message: Any, field_name: str, serialized: bytes) -> int:
    """Offset of the raw payload of bytes field ``field_name`` inside ``serialized``."""
    payload = getattr(message, field_name)
    stripped = type(message)()
    stripped.CopyFrom(message)
    stripped.ClearField(field_name)
    s0 = stripped.SerializeToString(deterministic=True)
    i = 0
    while i < len(s0) and s0[i] == serialized[i]:
        i += 1
    # at i: one tag byte (field number <= 15), then the varint length, then the payload
    j = i + 1
    while serialized[j] & 0x80:
        j += 1
    off = j + 1
    if serialized[off : off + len(payload)] != payload:
        raise EpisodeFormatError(f"cannot locate the {field_name!r} payload of a {type(message).__name__}")
    return off


@dataclass
class EpisodeScan:
    """The index rows of one episode file: what ``goinav generate`` puts in the Parquet indexes."""

    meta: dict[str, Any]
    image_encoding: str
    n_frames: int
    positions: np.ndarray
    actions: np.ndarray
    collided: np.ndarray
    clipped: np.ndarray
    rgb_offsets: np.ndarray
    rgb_lengths: np.ndarray
    prior_offsets: dict[str, np.ndarray]
    prior_lengths: dict[str, np.ndarray]
    topic_counts: dict[str, int]
    log_times: dict[str, list[int]]
    summary_counts: dict[str, int]  # the MCAP Statistics record's per-topic message counts


def parse_meta(record: dict[str, str]) -> dict[str, Any]:
    """The ``episode`` metadata record with its JSON values decoded."""
    out: dict[str, Any] = {}
    for k, v in record.items():
        try:
            out[k] = json.loads(v)
        except json.JSONDecodeError:
            out[k] = v
    return out


def scan_episode(data: bytes, where: str = "<episode>") -> EpisodeScan:
    """Index an episode file from its bytes: metadata, poses, actions and payload byte ranges."""
    scan = scan_mcap(data, where)
    if "episode" not in scan.metadata:
        raise EpisodeFormatError(f"{where}: no 'episode' metadata record")
    meta = parse_meta(scan.metadata["episode"])
    fv = str(meta.get("format_version", ""))
    if fv.split(".")[0] != FORMAT_VERSION.split(".")[0]:
        raise EpisodeFormatError(f"{where}: format version {fv!r} is not {FORMAT_VERSION.split('.')[0]}.x")
    topic_counts: dict[str, int] = {}
    log_times: dict[str, list[int]] = {}
    for m in scan.messages:
        t = scan.topic_of(m) if m.channel_id in scan.channels else None
        if t is None:
            raise EpisodeFormatError(f"{where}: message on unknown channel {m.channel_id}")
        topic_counts[t] = topic_counts.get(t, 0) + 1
        log_times.setdefault(t, []).append(m.log_time)
    try:
        poses = [PoseInFrame.FromString(m.data) for m in scan.by_topic(TOPIC_POSE)]
        acts = [Action.FromString(m.data) for m in scan.by_topic(TOPIC_ACTION)]
        rgb_msgs = scan.by_topic(TOPIC_RGB)
        img_schema = {scan.channels[c][0]: scan.schemas[scan.channels[c][1]] for c in scan.channels}[
            TOPIC_RGB
        ]
    except KeyError as e:
        raise EpisodeFormatError(f"{where}: missing topic or schema {e}") from None
    except Exception as e:  # protobuf DecodeError and friends
        raise EpisodeFormatError(f"{where}: cannot decode a message: {e}") from None
    encoding = "raw" if img_schema == "foxglove.RawImage" else "png"
    img_cls = RawImage if encoding == "raw" else CompressedImage
    n = len(poses)
    if len(rgb_msgs) != n or len(acts) != n - 1:
        raise EpisodeFormatError(
            f"{where}: {n} poses, {len(rgb_msgs)} images and {len(acts)} actions do not match"
        )

    def payload_ranges(msgs: list[McapMessage], cls: Any) -> tuple[np.ndarray, np.ndarray]:
        offs, lens = np.empty(len(msgs), np.int64), np.empty(len(msgs), np.int64)
        for i, m in enumerate(msgs):
            msg = cls.FromString(m.data)
            offs[i] = (m.offset + _bytes_field_offset(msg, "data", m.data)) if m.offset >= 0 else -1
            lens[i] = len(msg.data)
        return offs, lens

    rgb_off, rgb_len = payload_ranges(rgb_msgs, img_cls)
    p_off, p_len = {}, {}
    for topic in sorted(topic_counts):
        if topic.startswith(LOCAL_PREFIX):
            msgs = scan.by_topic(topic)
            if len(msgs) != n:
                raise EpisodeFormatError(f"{where}: {topic} has {len(msgs)} messages for {n} frames")
            p_off[topic[len(LOCAL_PREFIX) :]], p_len[topic[len(LOCAL_PREFIX) :]] = payload_ranges(
                msgs, PointCloud
            )
    return EpisodeScan(
        meta=meta,
        image_encoding=encoding,
        n_frames=n,
        positions=np.array([[p.pose.position.x, p.pose.position.z] for p in poses], dtype=np.float64).reshape(
            n, 2
        ),
        actions=np.array([[a.dx, a.dz] for a in acts], dtype=np.float64).reshape(n - 1, 2),
        collided=np.array([a.collided for a in acts], dtype=bool),
        clipped=np.array([a.clipped for a in acts], dtype=bool),
        rgb_offsets=rgb_off,
        rgb_lengths=rgb_len,
        prior_offsets=p_off,
        prior_lengths=p_len,
        topic_counts=topic_counts,
        log_times=log_times,
        summary_counts={scan.channels[c][0]: n for c, n in scan.summary_counts.items() if c in scan.channels},
    )


def decode_image(
    payload: bytes, encoding: str, shape: tuple[int, int] = (C.IMAGE_SIZE, C.IMAGE_SIZE)
) -> np.ndarray:
    """Pixels (H, W, 3) uint8 of an image payload read at a stored offset."""
    if encoding == "raw":
        return np.frombuffer(payload, dtype=np.uint8).reshape(*shape, 3)
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(payload)).convert("RGB"))


def decode_points(payload: bytes) -> np.ndarray:
    """(N, 5) float32 points of a ``/prior/...`` payload."""
    return np.frombuffer(payload, dtype="<f4").reshape(-1, len(POINT_FIELDS))


def read_payload(f: Any, offset: int, length: int) -> bytes:
    """``length`` bytes at ``offset`` of an open binary file (os.pread when it has a descriptor)."""
    import os

    try:
        return os.pread(f.fileno(), length, offset)
    except (AttributeError, OSError, io.UnsupportedOperation):
        f.seek(offset)
        return f.read(length)


def read_episode(path: str | Path) -> EpisodeData:
    """Decode a whole episode file (tests, conversion, inspection; loaders use the offsets instead)."""
    path = Path(path)
    data = path.read_bytes()
    s = scan_episode(data, str(path))
    scan = scan_mcap(data, str(path))
    rgb = np.stack(
        [
            decode_image(data[o : o + n], s.image_encoding)
            for o, n in zip(s.rgb_offsets, s.rgb_lengths, strict=True)
        ]
    )
    goal_cls = RawImage if s.image_encoding == "raw" else CompressedImage
    goal = goal_cls.FromString(scan.by_topic(TOPIC_GOAL)[0].data)
    static = PointCloud.FromString(scan.by_topic(TOPIC_MAP)[0].data)
    local = {
        v: np.stack(
            [
                decode_points(data[o : o + n])
                for o, n in zip(s.prior_offsets[v], s.prior_lengths[v], strict=True)
            ]
        )
        for v in s.prior_offsets
    }
    return EpisodeData(
        meta=s.meta,
        rgb=rgb,
        goal_rgb=decode_image(goal.data, s.image_encoding),
        positions=s.positions,
        actions=s.actions,
        collided=s.collided,
        clipped=s.clipped,
        local_priors=local,
        static_prior=decode_points(static.data).copy(),
    )
