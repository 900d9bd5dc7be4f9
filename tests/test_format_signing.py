"""Signed bundles: keygen, sign, Index.open(trusted_keys=...), inspect's signer line.

A bundle with one byte changed (even with every checksum recomputed, as an attacker would),
signed by another key, or not signed at all is refused when trusted keys are given."""

from __future__ import annotations

import contextlib
import io
import struct
import subprocess
import sys
import zlib
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("cryptography", reason="the 'sign' extra (PyCA cryptography) is not installed")

import test_sdk_helpers as H
from vforest.format import layout as L
from vforest.format import open_bundle, write_bundle
from vforest.format.signing import (
    BadSignatureError,
    SignatureError,
    UnsignedBundleError,
    UntrustedSignerError,
    generate_key_pair,
    load_private_key,
    read_signature,
    sign_bundle,
    signature_path,
    verify_bundle,
)
from vforest.sdk import Index
from vforest.sdk.cli import main as vforest_main


def _run(argv: list[str]) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        rc = vforest_main(argv)
    return rc, out.getvalue(), err.getvalue()


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    d = tmp_path_factory.mktemp("signing")
    content = H.build_content(H.synthetic_images(8, seed=6), [f"i{i}" for i in range(8)], [f"p{i // 4}" for i in range(8)], k=2)
    bundle = d / "site.vfb"
    write_bundle(bundle, content, zstd_level=3)
    vendor = generate_key_pair(d / "vendor.key")
    other = generate_key_pair(d / "other.key")
    return {"dir": d, "bundle": bundle, "vendor": vendor, "other": other, "image": H.synthetic_images(4, seed=6)[1]}


def _copy(site, tmp_path, name="b.vfb", signed=True) -> Path:
    b = tmp_path / name
    b.write_bytes(site["bundle"].read_bytes())
    if signed:
        sign_bundle(b, site["vendor"][0])
    return b


def _rewrite_section_byte(path: Path, section_name: str) -> None:
    """Change one byte of a section and recompute its CRC and the header CRC: the reader accepts it."""
    data = bytearray(path.read_bytes())
    f = L.HEADER_STRUCT.unpack(bytes(data[: L.HEADER_SIZE]))
    mo, ml, to, tl, count = f[7], f[8], f[9], f[10], f[11]
    table = np.frombuffer(bytes(data[to : to + tl]), dtype=L.SECTION_DTYPE).copy()
    i = next(k for k in range(count) if table[k]["name"].decode() == section_name)
    off, ln = int(table[i]["offset"]), int(table[i]["length"])
    data[off + ln // 2] ^= 0x01
    table[i]["crc32"] = zlib.crc32(bytes(data[off : off + ln]))
    data[to : to + tl] = table.tobytes()
    crc = zlib.crc32(bytes(data[to : to + tl]), zlib.crc32(bytes(data[mo : mo + ml]), zlib.crc32(bytes(data[: L.HEADER_CRC_OFFSET]))))
    data[L.HEADER_CRC_OFFSET : L.HEADER_SIZE] = struct.pack("<I", crc)
    path.write_bytes(bytes(data))


def test_keygen_cli_writes_a_private_key_only_its_owner_reads(tmp_path):
    rc, out, err = _run(["keygen", str(tmp_path / "k")])
    assert rc == 0, err
    assert (tmp_path / "k").stat().st_mode & 0o077 == 0
    assert b"PRIVATE KEY" in (tmp_path / "k").read_bytes() and b"PUBLIC KEY" in (tmp_path / "k.pub").read_bytes()
    assert "fingerprint  ed25519:" in out
    rc, _, err = _run(["keygen", str(tmp_path / "k")])
    assert rc != 0 and "refusing to overwrite" in err and "Traceback" not in err


def test_signed_bundle_opens_with_the_right_key(site, tmp_path):
    b = tmp_path / "s.vfb"
    b.write_bytes(site["bundle"].read_bytes())
    before = b.read_bytes()
    rc, out, err = _run(["sign", str(b), "--key", str(site["vendor"][0])])
    assert rc == 0, err
    assert b.read_bytes() == before  # signing leaves the bundle (and its checksums) untouched
    assert signature_path(b).stat().st_size == 152
    with Index.open(b, trusted_keys=[site["vendor"][1]]) as idx:
        assert idx.query(site["image"]).hits
    # several trusted keys, key given as PEM bytes or raw 32 bytes
    pem = site["vendor"][1].read_bytes()
    info = verify_bundle(b, [site["other"][1], pem])
    assert info.fingerprint == site["vendor"][2]
    assert verify_bundle(b, [read_signature(b).public_key]).bundle_size == len(before)
    rc, out, _ = _run(["verify", str(b), "--key", str(site["vendor"][1])])
    assert rc == 0 and site["vendor"][2] in out


def test_inspect_shows_the_signer(site, tmp_path):
    b = _copy(site, tmp_path)
    rc, out, err = _run(["inspect", str(b)])
    assert rc == 0, err
    assert f"signature     valid Ed25519 signature  signer {site['vendor'][2]}" in out
    rc, out, _ = _run(["inspect", str(site["bundle"])])
    assert "signature     none (unsigned)" in out
    _rewrite_section_byte(b, "images.string_data")
    rc, out, _ = _run(["inspect", str(b)])
    assert "signature     INVALID" in out


def test_one_changed_byte_is_refused_even_with_checksums_recomputed(site, tmp_path):
    # (a byte of a cluster's weights or norms no longer passes the format's own checks: those agree with the postings)
    for section in ("images.string_data", "image_descriptors"):
        b = _copy(site, tmp_path, f"{section.replace('/', '_')}.vfb")
        _rewrite_section_byte(b, section)
        with open_bundle(b) as bundle:  # the format's own checks pass: only the signature can tell
            bundle.verify()
        with pytest.raises(BadSignatureError, match="changed since it was signed"):
            Index.open(b, trusted_keys=[site["vendor"][1]])
    # a byte changed in a section's payload without recomputing anything
    b = _copy(site, tmp_path, "raw.vfb")
    data = bytearray(b.read_bytes())
    data[-100] ^= 0x40
    b.write_bytes(bytes(data))
    with pytest.raises(BadSignatureError):
        Index.open(b, trusted_keys=[site["vendor"][1]])


def test_other_key_unsigned_and_damaged_signatures_are_refused(site, tmp_path):
    b = _copy(site, tmp_path)
    with pytest.raises(UntrustedSignerError, match=site["vendor"][2]):
        Index.open(b, trusted_keys=[site["other"][1]])
    # signed by the other key, which is not trusted
    sign_bundle(b, site["other"][0])
    with pytest.raises(UntrustedSignerError):
        Index.open(b, trusted_keys=[site["vendor"][1]])
    # the other key's signature with the vendor's key written into it: the signature no longer verifies
    sig = bytearray(signature_path(b).read_bytes())
    sig[16:48] = read_signature(_copy(site, tmp_path, "v.vfb")).public_key
    signature_path(b).write_bytes(bytes(sig))
    with pytest.raises(BadSignatureError):
        Index.open(b, trusted_keys=[site["vendor"][1]])
    signature_path(b).write_bytes(bytes(sig[:100]))
    with pytest.raises(SignatureError, match="not a vforest signature"):
        Index.open(b, trusted_keys=[site["vendor"][1]])
    signature_path(b).unlink()
    with pytest.raises(UnsignedBundleError, match="not signed"):
        Index.open(b, trusted_keys=[site["vendor"][1]])
    with Index.open(b) as idx:  # no trusted keys: no signature needed
        assert idx.n_images == 8
    with pytest.raises(SignatureError, match="empty"):
        Index.open(b, trusted_keys=[])
    with pytest.raises(SignatureError, match="not an Ed25519 public key"):
        Index.open(b, trusted_keys=[b"not a key at all, definitely"])
    # the vendor's private key would verify this signature, but it must never be shipped as a trusted key
    private_path = site["vendor"][0]
    for private in (private_path, private_path.read_bytes(), load_private_key(private_path)):
        with pytest.raises(SignatureError, match="is a private key; a trusted key must be the public one"):
            Index.open(b, trusted_keys=[private])
    rc, _, err = _run(["query", str(b), str(tmp_path / "x.jpg"), "--trusted-key", str(private_path)])
    assert rc == 2 and "is a private key" in err and len(err.strip().splitlines()) == 1
    rc, _, err = _run(["query", str(b), str(tmp_path / "x.jpg"), "--trusted-key", str(site["vendor"][1])])
    assert rc == 2 and "not signed" in err and "Traceback" not in err and len(err.strip().splitlines()) == 1


def test_without_cryptography_the_runtime_opens_unsigned_use_and_says_what_to_install(site, tmp_path):
    b = _copy(site, tmp_path)
    code = (
        "import sys; sys.modules['cryptography'] = None\n"
        "from vforest.sdk import Index\n"
        f"Index.open({str(b)!r}).close()\n"
        "try:\n"
        f"    Index.open({str(b)!r}, trusted_keys=[{str(site['vendor'][1])!r}])\n"
        "except ValueError as e:\n"
        "    print(type(e).__name__, e)\n"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith("SigningUnavailableError") and "vforest[sign]" in r.stdout


def test_a_signature_path_that_is_a_directory_is_refused_in_plain_words(site, tmp_path):
    b = _copy(site, tmp_path, signed=False)
    signature_path(b).mkdir()
    with pytest.raises(SignatureError, match="is not a regular file"):
        read_signature(b)
    with pytest.raises(SignatureError, match="is not a regular file"):
        Index.open(b, trusted_keys=[site["vendor"][1]])
