"""The MCAP episode format: Foxglove schemas, the simulated clock, payload offsets, CRCs, determinism."""

from __future__ import annotations

import subprocess
import sys
import zlib

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.stream_reader import StreamReader

from goinav_data.mcap_io import (
    BLOCK_NS,
    FORMAT_VERSION,
    LOCAL_PREFIX,
    TOPIC_ACTION,
    TOPIC_GOAL,
    TOPIC_MAP,
    TOPIC_POSE,
    TOPIC_RGB,
    TOPIC_TF,
    EpisodeData,
    EpisodeFormatError,
    check_mcap_crcs,
    crc32,
    decode_image,
    decode_points,
    display_prior,
    encode_episode,
    read_episode,
    scan_episode,
    scan_mcap,
)


def synthetic(n_steps: int = 5, seed: int = 0) -> EpisodeData:
    rng = np.random.default_rng(seed)
    f = n_steps + 1
    return EpisodeData(
        meta={"episode_id": "e0", "format_version": FORMAT_VERSION, "job": {"layout_id": 3}, "seed": seed},
        rgb=rng.integers(0, 256, (f, 256, 256, 3), dtype=np.uint8),
        goal_rgb=rng.integers(0, 256, (256, 256, 3), dtype=np.uint8),
        positions=rng.normal(size=(f, 2)),
        actions=rng.uniform(-0.28, 0.28, size=(n_steps, 2)),
        collided=rng.random(n_steps) < 0.5,
        clipped=rng.random(n_steps) < 0.2,
        local_priors={
            "aligned-canonical": rng.normal(size=(f, 1024, 5)).astype(np.float32),
            "shuffled_map_barrier": rng.normal(size=(f, 1024, 5)).astype(np.float32),
        },
        static_prior=rng.normal(size=(50, 5)).astype(np.float32),
    )


@pytest.fixture(scope="module")
def episode_bytes() -> tuple[EpisodeData, bytes]:
    ep = synthetic()
    return ep, encode_episode(ep)


def test_same_episode_same_bytes(episode_bytes):
    ep, data = episode_bytes
    assert encode_episode(synthetic()) == data
    assert encode_episode(synthetic(seed=1)) != data


def test_same_bytes_in_another_process(episode_bytes, tmp_path):
    _, data = episode_bytes
    code = (
        "import sys; sys.path.insert(0, '.'); from tests.test_mcap_io import synthetic; "
        "from goinav_data.mcap_io import encode_episode; "
        f"open({str(tmp_path / 'b.mcap')!r}, 'wb').write(encode_episode(synthetic()))"
    )
    subprocess.run([sys.executable, "-c", code], check=True, timeout=120)
    assert (tmp_path / "b.mcap").read_bytes() == data


@pytest.mark.parametrize("encoding", ["raw", "png"])
def test_round_trip_is_lossless(tmp_path, encoding):
    ep = synthetic(n_steps=3)
    path = tmp_path / "e.mcap"
    path.write_bytes(encode_episode(ep, image_encoding=encoding))
    back = read_episode(path)
    assert np.array_equal(back.rgb, ep.rgb) and np.array_equal(back.goal_rgb, ep.goal_rgb)
    assert np.array_equal(back.positions, ep.positions) and np.array_equal(back.actions, ep.actions)
    assert np.array_equal(back.collided, ep.collided) and np.array_equal(back.clipped, ep.clipped)
    for v, q in ep.local_priors.items():
        assert np.array_equal(back.local_priors[v], q)
    assert np.array_equal(back.static_prior, ep.static_prior)
    assert back.meta["job"] == {"layout_id": 3} and back.meta["seed"] == 0


def test_foxglove_schemas_topics_and_counts(episode_bytes, tmp_path):
    ep, data = episode_bytes
    path = tmp_path / "e.mcap"
    path.write_bytes(data)
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        schemas = {
            summary.channels[c].topic: summary.schemas[summary.channels[c].schema_id].name
            for c in summary.channels
        }
        counts = {summary.channels[c].topic: n for c, n in summary.statistics.channel_message_counts.items()}
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
    assert schemas[TOPIC_RGB] == "foxglove.RawImage"
    assert schemas[TOPIC_GOAL] == "foxglove.RawImage"
    assert schemas[TOPIC_POSE] == "foxglove.PoseInFrame"
    assert schemas[TOPIC_TF] == "foxglove.FrameTransforms"
    assert schemas[TOPIC_MAP] == "foxglove.PointCloud"
    assert schemas[LOCAL_PREFIX + "aligned-canonical"] == "foxglove.PointCloud"
    assert schemas[TOPIC_ACTION] == "goinav.Action"
    f = len(ep.positions)
    assert counts[TOPIC_RGB] == counts[TOPIC_POSE] == counts[LOCAL_PREFIX + "shuffled_map_barrier"] == f
    assert counts[TOPIC_ACTION] == f - 1 and counts[TOPIC_MAP] == counts[TOPIC_GOAL] == 1
    assert meta["episode"]["format_version"] == FORMAT_VERSION
    # the whole file passes the reference reader's chunk and data-section CRC checks
    with open(path, "rb") as fh:
        assert sum(1 for _ in StreamReader(fh, validate_crcs=True).records) > 0


def test_timestamps_are_the_simulated_block_clock(episode_bytes):
    ep, data = episode_bytes
    s = scan_episode(data)
    f = len(ep.positions)
    assert s.log_times[TOPIC_RGB] == [k * BLOCK_NS for k in range(f)]
    assert BLOCK_NS == 400_000_000
    assert s.log_times[TOPIC_ACTION] == [k * BLOCK_NS for k in range(f - 1)]
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage

    scan = scan_mcap(data)
    stamps = [RawImage.FromString(m.data).timestamp for m in scan.by_topic(TOPIC_RGB)]
    assert [t.seconds * 10**9 + t.nanos for t in stamps] == [k * BLOCK_NS for k in range(f)]


def test_payload_offsets_point_at_the_pixels_and_points(episode_bytes):
    ep, data = episode_bytes
    s = scan_episode(data)
    for k in range(len(ep.positions)):
        o, n = s.rgb_offsets[k], s.rgb_lengths[k]
        assert n == 256 * 256 * 3
        assert np.array_equal(decode_image(data[o : o + n], "raw"), ep.rgb[k])
        for v in ep.local_priors:
            o, n = s.prior_offsets[v][k], s.prior_lengths[v][k]
            assert np.array_equal(decode_points(data[o : o + n]), ep.local_priors[v][k])


def test_compressed_chunks_are_readable_but_have_no_offsets():
    data = encode_episode(synthetic(n_steps=2), chunk_compression="lz4")
    s = scan_episode(data)
    assert (s.rgb_offsets == -1).all() and s.n_frames == 3


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda d: d[: len(d) // 2], "truncated"),
        (lambda d: d[:-1], "truncated"),
        (lambda d: b"garbage!" + d[8:], "not an MCAP file"),
        (lambda d: d[:300_000] + bytes([d[300_000] ^ 1]) + d[300_001:], "CRC"),
        (lambda d: d[:-40] + bytes([d[-40] ^ 0xFF]) + d[-39:], ""),
    ],
)
def test_damage_is_detected_with_one_line(episode_bytes, damage, message):
    _, data = episode_bytes
    with pytest.raises(EpisodeFormatError) as e:
        scan_episode(damage(data), "x.mcap")
    assert message in str(e.value) and "\n" not in str(e.value) and str(e.value).startswith("x.mcap")


@pytest.mark.parametrize("n", [0, 1, 15, 16, 17, 63, 64, 65, 255, 4096, 4097, (1 << 20) + 7])
def test_fast_crc32_is_zlibs(n):
    """The fast path (zlib-ng) against the reference (zlib): every length class of its folding loops,
    unaligned views, a running start value."""
    data = np.random.default_rng(n).integers(0, 256, n + 3, dtype=np.uint8).tobytes()
    view = memoryview(data)[3:]
    assert crc32(view) == zlib.crc32(view)
    assert crc32(view, 0x1234ABCD) == zlib.crc32(view, 0x1234ABCD)
    assert crc32(view[: n // 2], crc32(b"x")) == zlib.crc32(view[: n // 2], zlib.crc32(b"x"))


def test_loader_check_catches_every_chunk_byte(episode_bytes):
    """``check_mcap_crcs`` (the loaders' check) refuses a flip inside any frame's pixels (each in a
    chunk's records): the first, middle and last byte of every frame."""
    _, data = episode_bytes
    check_mcap_crcs(data, "x.mcap")
    scan = scan_episode(data, "x.mcap")
    spots = [
        o + d for o, n in zip(scan.rgb_offsets, scan.rgb_lengths, strict=True) for d in (0, n // 2, n - 1)
    ]
    for at in spots:
        bad = bytearray(data)
        bad[at] ^= 0x10
        with pytest.raises(EpisodeFormatError, match="CRC"):
            check_mcap_crcs(bytes(bad), "x.mcap")


def test_wrong_major_version_is_refused():
    ep = synthetic(n_steps=1)
    ep.meta["format_version"] = "2.0.0"
    with pytest.raises(EpisodeFormatError, match="format version"):
        scan_episode(encode_episode(ep))


def test_bad_episode_data_is_refused():
    ep = synthetic(n_steps=2)
    ep.actions = ep.actions[:1]
    with pytest.raises(ValueError, match="actions"):
        encode_episode(ep)
    ep = synthetic(n_steps=2)
    ep.positions[0, 0] = np.nan
    with pytest.raises(ValueError, match="finite"):
        encode_episode(ep)


def test_display_prior_keeps_one_original_point_per_voxel():
    pts = np.array(
        [[0.01, 0, 0.01, 1, 0], [0.02, 0, 0.03, 1, 0], [0.5, 0, 0.5, 0, 1], [0.11, 0, 0.0, 1, 0]], np.float32
    )
    out = display_prior(pts, voxel=0.1)
    assert np.array_equal(out, pts[[0, 2, 3]])
