"""A bundle is untrusted input: every malformed file must raise a BundleError subclass, never crash."""

from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest
import zstandard
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from vforest.format import (
    BundleError,
    BundleIOError,
    CorruptBundleError,
    DecompressionError,
    ForeignFileError,
    TruncatedBundleError,
    open_bundle,
    write_bundle,
)
from vforest.format import layout as L
from vforest.format.testing import make_synthetic_content

from test_format_roundtrip import reseal  # noqa: E402


def full_read(path: Path, **kw) -> None:
    """Touch every accessor of the bundle."""
    with open_bundle(path, **kw) as b, np.errstate(all="ignore"):
        b.header, b.producer, b.created_unix, b.build_report_json  # noqa: B018
        b.model, b.global_config, b.local_config, b.decomposition  # noqa: B018
        for i in range(b.n_images):
            b.image(i)
        b.images()
        float(np.asarray(b.image_descriptors, dtype=np.float64).sum())
        for i in range(b.n_clusters):
            b.cluster_info(i)
            cl = b.cluster(i)
            cl.inverted.offsets.sum(), cl.tree.centres.sum()  # noqa: B018
        b.onnx_model_bytes()
        b.sections  # noqa: B018
        b.verify()


@pytest.fixture(scope="module")
def small_bytes(tmp_path_factory) -> bytes:
    p = tmp_path_factory.mktemp("fz") / "small.vfb"
    write_bundle(p, make_synthetic_content(n_images=10, n_clusters=2, dim=8, seed=5, branching=3, depth=2, words_per_image=12))
    full_read(p)
    return p.read_bytes()


def _sections(data: bytes) -> np.ndarray:
    h = L.HEADER_STRUCT.unpack(data[: L.HEADER_SIZE])
    return np.frombuffer(data[h[9] : h[9] + h[10]], dtype=L.SECTION_DTYPE).copy()


def _put_sections(data: bytearray, tab: np.ndarray) -> bytearray:
    h = L.HEADER_STRUCT.unpack(bytes(data[: L.HEADER_SIZE]))
    data[h[9] : h[9] + h[10]] = tab.tobytes()
    return reseal(data)


def _index(tab: np.ndarray, name: str) -> int:
    return int(np.flatnonzero(tab["name"] == name.encode())[0])


def _write(tmp_path: Path, data: bytes, name: str = "x.vfb") -> Path:
    p = tmp_path / name
    p.write_bytes(bytes(data))
    return p


# ------------------------------------------------------------------ not bundles
def test_zero_byte_file(tmp_path):
    with pytest.raises(TruncatedBundleError, match="empty"):
        open_bundle(_write(tmp_path, b""))


def test_directory_and_missing(tmp_path):
    with pytest.raises(BundleIOError, match="directory"):
        open_bundle(tmp_path)
    with pytest.raises(BundleIOError, match="no such file"):
        open_bundle(tmp_path / "nope.vfb")


@pytest.mark.parametrize("payload", [b"\x89PNG\r\n\x1a\n" + b"\0" * 200, b"PK\x03\x04" + b"x" * 300, b"hello world\n", b"\x89VFB\r\n\x1a\nXXXX" + b"\0" * 200])
def test_foreign_files(tmp_path, payload):
    with pytest.raises(ForeignFileError, match="not a vforest bundle"):
        open_bundle(_write(tmp_path, payload))


# ------------------------------------------------------------------ truncation
def test_truncation_at_every_boundary_and_random_points(tmp_path, small_bytes):
    tab = _sections(small_bytes)
    h = L.HEADER_STRUCT.unpack(small_bytes[: L.HEADER_SIZE])
    cuts = {1, 7, 8, 12, 64, L.HEADER_SIZE - 1, L.HEADER_SIZE, h[7] + h[8], h[9], h[9] + h[10], len(small_bytes) - 1}
    for e in tab:
        cuts |= {int(e["offset"]), int(e["offset"]) + int(e["length"]) // 2, int(e["offset"]) + int(e["length"]) - 1}
    rng = np.random.default_rng(0)
    cuts |= set(int(x) for x in rng.integers(1, len(small_bytes), 60))
    for cut in sorted(c for c in cuts if 0 < c < len(small_bytes)):
        p = _write(tmp_path, small_bytes[:cut])
        with pytest.raises(TruncatedBundleError, match="truncated"):
            open_bundle(p)


def test_trailing_garbage(tmp_path, small_bytes):
    with pytest.raises(CorruptBundleError, match="trailing"):
        open_bundle(_write(tmp_path, small_bytes + b"\0" * 64))


# ------------------------------------------------------------------ crafted tables
def test_section_outside_file(tmp_path, small_bytes):
    tab = _sections(small_bytes)
    i = _index(tab, "image_descriptors")
    tab[i]["offset"] = len(small_bytes) + 64
    with pytest.raises(CorruptBundleError, match=r"section \d+ \('image_descriptors'\).*outside"):
        open_bundle(_write(tmp_path, _put_sections(bytearray(small_bytes), tab)))
    tab = _sections(small_bytes)
    tab[i]["length"] = 2**64 - 1  # would wrap around
    with pytest.raises(CorruptBundleError, match="outside"):
        open_bundle(_write(tmp_path, _put_sections(bytearray(small_bytes), tab)))


def test_section_inside_metadata_or_misaligned(tmp_path, small_bytes):
    tab = _sections(small_bytes)
    tab[0]["offset"] = 128
    with pytest.raises(CorruptBundleError, match="outside the data area"):
        open_bundle(_write(tmp_path, _put_sections(bytearray(small_bytes), tab)))
    tab = _sections(small_bytes)
    tab[3]["offset"] += 4
    with pytest.raises(CorruptBundleError, match="aligned"):
        open_bundle(_write(tmp_path, _put_sections(bytearray(small_bytes), tab)))


def test_overlapping_sections(tmp_path, small_bytes):
    tab = _sections(small_bytes)
    tab[4]["offset"] = tab[3]["offset"]
    with pytest.raises(CorruptBundleError, match="overlap"):
        open_bundle(_write(tmp_path, _put_sections(bytearray(small_bytes), tab)))


def test_bad_dtype_codec_shape(tmp_path, small_bytes):
    for field, value, msg in (("dtype", 77, "dtype"), ("codec", 9, "codec"), ("ndim", 9, "dimensions")):
        tab = _sections(small_bytes)
        tab[2][field] = value
        with pytest.raises(CorruptBundleError, match=msg):
            open_bundle(_write(tmp_path, _put_sections(bytearray(small_bytes), tab)))
    tab = _sections(small_bytes)
    i = _index(tab, "image_descriptors")
    tab[i]["shape"][0] += 1  # shape no longer matches the byte length
    p = _write(tmp_path, _put_sections(bytearray(small_bytes), tab))
    with pytest.raises(CorruptBundleError, match="image_descriptors.*shape"):
        open_bundle(p)  # checked from the section table at open


def _replace_payload(data: bytes, name: str, payload: bytes, ulen: int, shape: tuple[int, ...]) -> bytearray:
    """Move section ``name`` to a new, 64-aligned slot at the end of the file holding ``payload`` (valid CRC)."""
    buf = bytearray(data)
    tab = _sections(data)
    i = _index(tab, name)
    off = L.align(len(buf))
    buf += b"\0" * (off - len(buf)) + payload
    buf += b"\0" * (L.align(len(buf)) - len(buf))
    buf[24:32] = len(buf).to_bytes(8, "little")  # header file_size
    tab[i]["offset"] = off
    tab[i]["length"] = len(payload)
    tab[i]["uncompressed_length"] = ulen
    tab[i]["crc32"] = zlib.crc32(payload)
    tab[i]["shape"] = list(shape) + [0] * (4 - len(shape))
    tab[i]["ndim"] = len(shape)
    tab[i]["codec"] = L.CODEC_ZSTD
    return _put_sections(buf, tab)


def test_bomb_declared_small_decodes_large(tmp_path, small_bytes):
    name = "cluster/0/inverted.images"
    tab = _sections(small_bytes)
    n = int(tab[_index(tab, name)]["uncompressed_length"]) // 4
    big = zstandard.ZstdCompressor(level=3, write_content_size=False).compress(b"\0" * (64 << 20))
    p = _write(tmp_path, _replace_payload(small_bytes, name, big, n * 4, (n,)))
    with open_bundle(p) as b:
        with pytest.raises(DecompressionError, match="cluster 0 inverted.images"):
            b.cluster(0)
    # honest frame header but the content does not match the declared size
    lie = zstandard.ZstdCompressor(level=3).compress(b"\1" * (n * 4 + 4096))
    p = _write(tmp_path, _replace_payload(small_bytes, name, lie, n * 4, (n,)))
    with open_bundle(p) as b:
        with pytest.raises(DecompressionError, match="declares"):
            b.cluster(0)


def _declare_huge(small_bytes: bytes, name: str, huge: int, itemsize: int) -> bytearray:
    tab = _sections(small_bytes)
    e = tab[_index(tab, name)]
    e["uncompressed_length"] = huge * itemsize
    e["shape"][0] = huge
    e["codec"] = L.CODEC_ZSTD
    tab[_index(tab, name)] = e
    return _put_sections(bytearray(small_bytes), tab)


def test_bomb_declared_huge(tmp_path, small_bytes):
    # a cluster section: its shape no longer matches the cluster's counts, refused at open
    p = _write(tmp_path, _declare_huge(small_bytes, "cluster/1/inverted.weights", 1 << 40, 4))
    with pytest.raises(CorruptBundleError, match="inverted.weights.*expected"):
        open_bundle(p)
    # a section of free length: over the embedded-model limit at open, else refused before decoding
    with pytest.raises(CorruptBundleError, match="limit"):
        open_bundle(_write(tmp_path, _declare_huge(small_bytes, "model.onnx", 1 << 40, 1)))
    p = _write(tmp_path, _declare_huge(small_bytes, "model.onnx", 500 << 20, 1))
    with open_bundle(p) as b:
        with pytest.raises(DecompressionError, match="more than zstd can produce"):
            b.onnx_model_bytes()
    # plausible for zstd, but over the reader's per-section ceiling
    payload = zstandard.ZstdCompressor(level=3).compress(b"\0" * (4 << 20))
    p = _write(tmp_path, _replace_payload(small_bytes, "model.onnx", payload, 4 << 20, (4 << 20,)))
    with open_bundle(p, max_section_bytes=1 << 20) as b:
        with pytest.raises(DecompressionError, match="over the limit"):
            b.onnx_model_bytes()


def test_valid_crc_but_bad_semantics(tmp_path, small_bytes):
    """Checksums prove nothing against a crafted file: cluster arrays are checked for meaning too."""
    name = "cluster/0/tree.children"
    tab = _sections(small_bytes)
    e = tab[_index(tab, name)]
    shape = tuple(int(x) for x in e["shape"][: e["ndim"]])
    children = np.full(shape, -1, dtype="<i4")
    children[1, 0] = 0  # a cycle back to the root
    raw = zstandard.ZstdCompressor(level=3).compress(children.tobytes())
    p = _write(tmp_path, _replace_payload(small_bytes, name, raw, children.nbytes, shape))
    with open_bundle(p) as b:
        with pytest.raises(CorruptBundleError, match=r"cluster 0: tree children\[1, 0\]"):
            b.cluster(0)


def test_flipped_section_byte_detected_on_first_use_and_by_verify(tmp_path, small_bytes):
    tab = _sections(small_bytes)
    for name, touch in (("cluster/1/inverted.offsets", lambda b: b.cluster(1)), ("image_descriptors", lambda b: b.image_descriptors),
                        ("images.string_data", lambda b: b.images())):
        e = tab[_index(tab, name)]
        buf = bytearray(small_bytes)
        buf[int(e["offset"]) + int(e["length"]) // 2] ^= 0x10
        p = _write(tmp_path, buf)
        with open_bundle(p) as b:
            b.cluster_info(1)  # metadata-only access still works
            with pytest.raises(CorruptBundleError, match="checksum mismatch"):
                touch(b)
        with open_bundle(p) as b:
            with pytest.raises(CorruptBundleError, match=f"'{name}'.*checksum"):
                b.verify()


def test_metadata_flip_detected_at_open(tmp_path, small_bytes):
    buf = bytearray(small_bytes)
    buf[L.HEADER_SIZE + 40] ^= 1
    with pytest.raises(CorruptBundleError, match="checksum"):
        open_bundle(_write(tmp_path, buf))


# ------------------------------------------------------------------ fuzz
ACCEPTED, REFUSED = "accepted", "refused"


def _outcome(tmp_path: Path, data: bytes) -> str:
    """Read the bundle through every accessor: ACCEPTED, or REFUSED with a BundleError (anything else escapes)."""
    p = _write(tmp_path, data, "fuzz.vfb")
    try:
        full_read(p, cache_bytes=4096)
    except BundleError:
        return REFUSED
    return ACCEPTED


def _crc_covered(data: bytes) -> np.ndarray:
    """Which bytes a CRC covers (SPEC §2, §4, §6): the 128-byte header (its CRC field included), the metadata,
    the section table and every section's stored bytes.  The rest is alignment padding, which readers ignore."""
    h = L.HEADER_STRUCT.unpack(data[: L.HEADER_SIZE])
    covered = np.zeros(len(data), dtype=bool)
    covered[: L.HEADER_SIZE] = True
    covered[h[7] : h[7] + h[8]] = True
    covered[h[9] : h[9] + h[10]] = True
    for e in _sections(data):
        covered[int(e["offset"]) : int(e["offset"]) + int(e["length"])] = True
    return covered


def _draw_edits(data, buf: bytearray, positions, new_value) -> None:
    """1-3 edits of ``buf``: a position drawn from ``positions``, its byte replaced by ``new_value(data, old)``."""
    for _ in range(data.draw(st.integers(1, 3))):
        pos = data.draw(positions)
        buf[pos] = new_value(data, buf[pos])


_FUZZ = dict(deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow], derandomize=True)


def test_fuzz_byte_flips_anywhere(tmp_path, small_bytes):
    """Flip 1-4 random bytes (anywhere): a change in any CRC-covered byte is refused with a BundleError; a change
    only in alignment padding reads cleanly; nothing else escapes."""
    covered = _crc_covered(small_bytes)
    assert not covered.all()  # the bundle has padding, so both kinds of flips are drawn
    original = np.frombuffer(small_bytes, dtype=np.uint8)
    seen = {ACCEPTED: 0, REFUSED: 0}

    @settings(max_examples=1200, **_FUZZ)
    @given(data=st.data())
    def flip(data):
        buf = bytearray(small_bytes)
        for _ in range(data.draw(st.integers(1, 4))):
            pos = data.draw(st.integers(0, len(buf) - 1))
            buf[pos] ^= data.draw(st.integers(1, 255))
        changed = np.flatnonzero(np.frombuffer(bytes(buf), dtype=np.uint8) != original)
        got = _outcome(tmp_path, bytes(buf))
        seen[got] += 1
        if covered[changed].any():
            assert got == REFUSED, f"flipped CRC-covered bytes {changed[covered[changed]].tolist()} were accepted"
        else:
            assert got == ACCEPTED, f"flips only in padding {changed.tolist()} were refused"

    flip()
    assert seen[REFUSED] > 0 and seen[ACCEPTED] > 0, seen


def test_fuzz_resealed_front_matter(tmp_path, small_bytes):
    """Adversarial: mutate header/metadata/section table, then fix the CRC so the checked accessors are exercised:
    only BundleErrors escape, and the fuzz reaches both outcomes (refused, and read cleanly despite the edit)."""
    h = L.HEADER_STRUCT.unpack(small_bytes[: L.HEADER_SIZE])
    end = h[9] + h[10]
    seen = {ACCEPTED: 0, REFUSED: 0}

    def new_value(data, old: int) -> int:
        if data.draw(st.booleans()):
            return old ^ (1 << data.draw(st.integers(0, 7)))
        return data.draw(st.sampled_from([0, 1, 0x7F, 0x80, 0xFF]))

    @settings(max_examples=800, **_FUZZ)
    @given(data=st.data())
    def mutate(data):
        buf = bytearray(small_bytes)
        _draw_edits(data, buf, st.integers(0, end - 1).filter(lambda x: not 124 <= x < 128), new_value)
        seen[_outcome(tmp_path, bytes(reseal(buf)))] += 1

    mutate()
    assert seen[REFUSED] > 0 and seen[ACCEPTED] > 0, seen


def test_fuzz_resealed_sections(tmp_path, small_bytes):
    """Adversarial: corrupt a section's payload and fix its CRC, so decoding and semantic checks are exercised:
    only BundleErrors escape, and the fuzz reaches both outcomes."""
    tab0 = _sections(small_bytes)
    seen = {ACCEPTED: 0, REFUSED: 0}

    @settings(max_examples=500, **_FUZZ)
    @given(data=st.data())
    def corrupt(data):
        tab = tab0.copy()
        i = data.draw(st.integers(0, len(tab) - 1))
        off, ln = int(tab[i]["offset"]), int(tab[i]["length"])
        if ln == 0:
            return
        buf = bytearray(small_bytes)
        _draw_edits(data, buf, st.integers(0, ln - 1).map(lambda x: off + x),
                    lambda data, old: data.draw(st.sampled_from([0, 1, 0x7F, 0x80, 0xFF, old ^ 1, old ^ 0x80])))
        tab[i]["crc32"] = zlib.crc32(bytes(buf[off : off + ln]))
        seen[_outcome(tmp_path, bytes(_put_sections(buf, tab)))] += 1

    corrupt()
    assert seen[REFUSED] > 0 and seen[ACCEPTED] > 0, seen


def test_non_finite_values_rejected(tmp_path, small_bytes):
    name = "cluster/1/idf"
    tab = _sections(small_bytes)
    e = tab[_index(tab, name)]
    n = int(e["shape"][0])
    idf = np.ones(n, dtype="<f4")
    idf[n // 2] = np.nan
    p = _write(tmp_path, _replace_payload(small_bytes, name, idf.tobytes(), idf.nbytes, (n,)))
    # _replace_payload marks it zstd; store it raw instead
    tab = _sections(p.read_bytes())
    tab[_index(tab, name)]["codec"] = L.CODEC_RAW
    p = _write(tmp_path, _put_sections(bytearray(p.read_bytes()), tab))
    with open_bundle(p) as b:
        with pytest.raises(CorruptBundleError, match="cluster 1: idf: contains NaN"):
            b.cluster(1)
