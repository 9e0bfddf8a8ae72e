"""Tests for the pure-Python TFRecord reader/writer (mtr_kinematic.data.tfrecord)."""

from __future__ import annotations

import os
import pickle

import pytest

from mtr_kinematic.data.tfrecord import TFRecordError, count_tfrecord, iter_tfrecord, masked_crc32c, write_tfrecord

RECORDS = [b"", b"a", b"hello world", bytes(range(256)) * 7, os.urandom(5000)]


def _crc32c_reference(data: bytes) -> int:
    """Bitwise CRC-32C (Castagnoli, reflected polynomial 0x82F63B78), written independently of the module."""
    crc = 0xFFFFFFFF
    for byte in data:
        crc ^= byte
        for _ in range(8):
            crc = (crc >> 1) ^ (0x82F63B78 if crc & 1 else 0)
    return crc ^ 0xFFFFFFFF


def test_masked_crc_matches_reference():
    # Known CRC-32C check value for "123456789" is 0xE3069283.
    assert _crc32c_reference(b"123456789") == 0xE3069283
    for data in [b"", b"123456789", bytes(range(100))]:
        c = _crc32c_reference(data)
        expected = ((((c >> 15) | (c << 17)) & 0xFFFFFFFF) + 0xA282EAD8) & 0xFFFFFFFF
        assert masked_crc32c(data) == expected


def test_round_trip(tmp_path):
    path = tmp_path / "sub" / "x.tfrecord"
    assert write_tfrecord(path, iter(RECORDS)) == len(RECORDS)
    got = list(iter_tfrecord(path))
    assert [i for i, _ in got] == list(range(len(RECORDS)))
    assert [r for _, r in got] == RECORDS
    assert count_tfrecord(path) == len(RECORDS)
    # Exact framing size: 8 + 4 + len + 4 per record.
    assert path.stat().st_size == sum(16 + len(r) for r in RECORDS)
    # No temp files left behind.
    assert sorted(p.name for p in path.parent.iterdir()) == ["x.tfrecord"]


def test_empty_file_has_no_records(tmp_path):
    path = tmp_path / "empty.tfrecord"
    assert write_tfrecord(path, []) == 0
    assert list(iter_tfrecord(path)) == []


def test_atomic_write_keeps_old_file_on_failure(tmp_path):
    path = tmp_path / "x.tfrecord"
    write_tfrecord(path, [b"old"])

    def bad_records():
        yield b"new"
        raise RuntimeError("generator failed")

    with pytest.raises(RuntimeError):
        write_tfrecord(path, bad_records())
    assert [r for _, r in iter_tfrecord(path)] == [b"old"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["x.tfrecord"]


def test_non_bytes_record_rejected(tmp_path):
    with pytest.raises(TypeError, match="record 1 is str"):
        write_tfrecord(tmp_path / "x.tfrecord", [b"ok", "not bytes"])
    assert not any(tmp_path.iterdir())


def _offsets(records):
    """Start offset of each record in a file written from `records`."""
    out, pos = [], 0
    for r in records:
        out.append(pos)
        pos += 16 + len(r)
    return out, pos


@pytest.mark.parametrize("cut_record", [1, 3, 4])
@pytest.mark.parametrize("where", ["header", "data", "footer"])
def test_truncated_file_names_record(tmp_path, cut_record, where):
    path = tmp_path / "t.tfrecord"
    write_tfrecord(path, RECORDS)
    offsets, total = _offsets(RECORDS)
    start = offsets[cut_record]
    length = len(RECORDS[cut_record])
    cut = {"header": start + 5, "data": start + 12 + length // 2, "footer": start + 12 + length + 2}[where]
    data = path.read_bytes()[:cut]
    path.write_bytes(data)
    seen = []
    with pytest.raises(TFRecordError) as info:
        for _, rec in iter_tfrecord(path):
            seen.append(rec)
    err = info.value
    assert err.index == cut_record
    assert err.path == str(path)
    assert "short read" in err.reason
    assert str(path) in str(err) and f"record {cut_record}" in str(err)
    assert seen == RECORDS[:cut_record]


@pytest.mark.parametrize("bad_record", [0, 2, 4])
def test_bit_flip_in_length_gives_length_crc_error(tmp_path, bad_record):
    path = tmp_path / "f.tfrecord"
    write_tfrecord(path, RECORDS)
    offsets, _ = _offsets(RECORDS)
    raw = bytearray(path.read_bytes())
    raw[offsets[bad_record] + 1] ^= 0x10
    path.write_bytes(bytes(raw))
    with pytest.raises(TFRecordError) as info:
        list(iter_tfrecord(path))
    assert info.value.index == bad_record
    assert info.value.reason == "bad length crc"


@pytest.mark.parametrize("bad_record", [1, 3, 4])
def test_bit_flip_in_data_gives_data_crc_error(tmp_path, bad_record):
    path = tmp_path / "f.tfrecord"
    write_tfrecord(path, RECORDS)
    offsets, _ = _offsets(RECORDS)
    raw = bytearray(path.read_bytes())
    raw[offsets[bad_record] + 12] ^= 0x01  # first payload byte
    path.write_bytes(bytes(raw))
    with pytest.raises(TFRecordError) as info:
        list(iter_tfrecord(path))
    assert info.value.index == bad_record
    assert info.value.reason == "bad data crc"
    # With verify=False the flipped payload is returned as is and framing still holds.
    got = [r for _, r in iter_tfrecord(path, verify=False)]
    assert len(got) == len(RECORDS)
    assert got[bad_record] != RECORDS[bad_record]


def test_error_is_picklable():
    err = TFRecordError("/x/y.tfrecord", 7, "bad data crc")
    back = pickle.loads(pickle.dumps(err))
    assert (back.path, back.index, back.reason) == ("/x/y.tfrecord", 7, "bad data crc")
    assert str(back) == str(err)


def test_gzip_file_rejected(tmp_path):
    import gzip

    path = tmp_path / "z.tfrecord"
    path.write_bytes(gzip.compress(b"\x00" * 64))
    with pytest.raises(TFRecordError, match="GZIP"):
        list(iter_tfrecord(path))


def test_missing_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.tfrecord"):
        list(iter_tfrecord(tmp_path / "nope.tfrecord"))


def test_interoperates_with_tensorflow(tmp_path):
    """Our files are read by tf.data.TFRecordDataset and TF-written files by our reader."""
    tf = pytest.importorskip("tensorflow")
    ours = tmp_path / "ours.tfrecord"
    write_tfrecord(ours, RECORDS)
    assert [bytes(x.numpy()) for x in tf.data.TFRecordDataset(str(ours))] == RECORDS

    theirs = tmp_path / "theirs.tfrecord"
    with tf.io.TFRecordWriter(str(theirs)) as writer:
        for r in RECORDS:
            writer.write(r)
    assert [r for _, r in iter_tfrecord(theirs)] == RECORDS
    assert theirs.read_bytes() == ours.read_bytes()


def test_reads_real_womd_scenario(womd_scenario_path):
    from waymo_open_dataset.protos import scenario_pb2

    records = list(iter_tfrecord(womd_scenario_path))
    assert len(records) >= 1
    scenario = scenario_pb2.Scenario.FromString(records[0][1])
    assert len(scenario.scenario_id) == 16
    assert len(scenario.timestamps_seconds) == 91
