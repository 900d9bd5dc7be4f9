"""Ed25519 signatures of bundles: ``vforest keygen``, ``vforest sign``, ``vforest verify``.

A signature is a sidecar file ``<bundle>.sig`` (SPEC.md §10), so signing leaves every byte of the
bundle, and so every checksum, as it was.  It signs the bundle's 128-byte header (whose CRC
covers the metadata and the section table with every section's CRC) and the SHA-256 of every
byte of the bundle: a CRC alone can be forged, a SHA-256 cannot.

Signing, key generation and verification use PyCA ``cryptography`` (the optional extra
``vforest[sign]``); reading who signed a bundle (:func:`read_signature`) needs only hashlib.
"""

from __future__ import annotations

import argparse
import hashlib
import hmac
import mmap
import os
import stat
import struct
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Iterable, Optional, Union

from . import layout as L
from .atomic import write_atomic
from .errors import BundleError

SIG_SUFFIX = ".sig"
SIG_MAGIC = b"\x89VFS\r\n\x1a\n"
SIG_VERSION = 1
ALG_ED25519 = 1
# magic, version, algorithm, reserved, public key, bundle sha256, bundle size, signature
SIG_STRUCT = struct.Struct("<8sHHI32s32sQ64s")
SIG_SIZE = SIG_STRUCT.size  # 152
SIGNED_PREFIX = 88  # the signature covers DOMAIN + sig[0:88] + the bundle header
DOMAIN = b"vforest bundle signature v1\x00"
_HASH_CHUNK = 8 << 20

KeySource = Union[str, "os.PathLike[str]", bytes, bytearray, Any]


class SignatureError(BundleError):
    """A bundle's signature is missing, malformed, wrong, or made with a key that is not trusted."""


class UnsignedBundleError(SignatureError):
    """trusted_keys were given but the bundle has no signature file."""


class UntrustedSignerError(SignatureError):
    """The bundle is signed, by a key that is not among the trusted keys."""


class BadSignatureError(SignatureError):
    """The signature does not match the bundle's bytes (the bundle or its signature was changed)."""


class SigningUnavailableError(SignatureError):
    """PyCA cryptography (the 'sign' extra) is not installed."""


class KeyError_(SignatureError):
    """A key file or key value cannot be read as an Ed25519 key (trailing underscore: not the builtin)."""


@dataclass(frozen=True)
class SignatureInfo:
    path: str  # the signature file
    public_key: bytes  # raw 32-byte Ed25519 public key of the signer
    bundle_sha256: str
    bundle_size: int
    signature: bytes

    @property
    def fingerprint(self) -> str:
        return fingerprint(self.public_key)


def fingerprint(public_key_raw: bytes) -> str:
    """``ed25519:`` and the first 32 hex digits of the SHA-256 of the raw public key."""
    return "ed25519:" + hashlib.sha256(bytes(public_key_raw)).hexdigest()[:32]


def signature_path(bundle_path: Union[str, "os.PathLike[str]"]) -> Path:
    p = Path(bundle_path)
    return p.with_name(p.name + SIG_SUFFIX)


def _crypto():
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives import serialization
        from cryptography.hazmat.primitives.asymmetric import ed25519
    except ImportError as exc:
        raise SigningUnavailableError(
            f"bundle signatures need PyCA cryptography, which is not installed ({exc}); "
            f"install it with: pip install 'vforest[sign]'"
        ) from None
    return ed25519, serialization, InvalidSignature


# ---------------------------------------------------------------------------------------- keys


def _read_key_bytes(source: Union[str, "os.PathLike[str]"]) -> bytes:
    p = Path(source)
    try:
        if p.stat().st_size > 64 << 10:
            raise KeyError_(f"key file {p} is larger than 64 KiB: not a key")
        return p.read_bytes()
    except FileNotFoundError:
        raise KeyError_(f"key file not found: {p}") from None
    except OSError as exc:
        raise KeyError_(f"cannot read key file {p}: {exc.strerror or exc}") from None


_PRIVATE_AS_TRUSTED = ("{what} is a private key; a trusted key must be the public one (KEY.pub from `vforest keygen`): "
                       "a private key shipped with an app lets anyone who has the app sign bundles")


def load_public_key(source: KeySource):
    """An Ed25519 public key from a cryptography key object, raw 32 bytes, PEM / OpenSSH text, or a file of those.
    A private key is refused: whoever holds the app would hold the signing key."""
    ed25519, serialization, _ = _crypto()
    if isinstance(source, ed25519.Ed25519PublicKey):
        return source
    if isinstance(source, ed25519.Ed25519PrivateKey):
        raise KeyError_(_PRIVATE_AS_TRUSTED.format(what="the key given"))
    what = "key"
    if isinstance(source, str) and source.lstrip().startswith(("-----BEGIN", "ssh-ed25519 ")):
        data = source.encode("ascii", "replace")
    elif isinstance(source, (str, os.PathLike)):
        what = f"key file {os.fspath(source)}"
        data = _read_key_bytes(source)
    elif isinstance(source, (bytes, bytearray, memoryview)):
        data = bytes(source)
    else:
        raise KeyError_(f"a trusted key must be a path, bytes or an Ed25519PublicKey, got {type(source).__name__}")
    try:
        if len(data) == 32:
            return ed25519.Ed25519PublicKey.from_public_bytes(data)
        text = data.lstrip()
        if text.startswith(b"ssh-ed25519 "):
            key = serialization.load_ssh_public_key(text)
        elif b"PRIVATE KEY" in text[:64]:
            raise KeyError_(_PRIVATE_AS_TRUSTED.format(what=what))
        else:
            key = serialization.load_pem_public_key(text)
    except (ValueError, TypeError) as exc:
        raise KeyError_(f"{what} is not an Ed25519 public key (PEM, OpenSSH or raw 32 bytes): {_line(exc)}") from None
    if not isinstance(key, ed25519.Ed25519PublicKey):
        raise KeyError_(f"{what} is a {type(key).__name__}, not an Ed25519 key")
    return key


def load_private_key(source: KeySource):
    """An Ed25519 private key from a key object, or a PEM (PKCS#8) / OpenSSH private key file or bytes."""
    ed25519, serialization, _ = _crypto()
    if isinstance(source, ed25519.Ed25519PrivateKey):
        return source
    what = "private key"
    if isinstance(source, (str, os.PathLike)):
        what = f"key file {os.fspath(source)}"
        data = _read_key_bytes(source)
    elif isinstance(source, (bytes, bytearray)):
        data = bytes(source)
    else:
        raise KeyError_(f"a signing key must be a path or bytes, got {type(source).__name__}")
    try:
        if b"OPENSSH PRIVATE KEY" in data[:64]:
            key = serialization.load_ssh_private_key(data, password=None)
        else:
            key = serialization.load_pem_private_key(data, password=None)
    except TypeError:
        raise KeyError_(f"{what} is encrypted; give an unencrypted Ed25519 key") from None
    except ValueError as exc:
        raise KeyError_(f"{what} is not an Ed25519 private key (PEM PKCS#8 or OpenSSH): {_line(exc)}") from None
    if not isinstance(key, ed25519.Ed25519PrivateKey):
        raise KeyError_(f"{what} is a {type(key).__name__}, not an Ed25519 key")
    return key


def _raw_public(key) -> bytes:
    _, serialization, _ = _crypto()
    return key.public_bytes(serialization.Encoding.Raw, serialization.PublicFormat.Raw)


def generate_key_pair(private_path: Union[str, "os.PathLike[str]"], *, overwrite: bool = False) -> tuple[Path, Path, str]:
    """Write a new Ed25519 key: ``private_path`` (PEM PKCS#8, mode 0600) and ``private_path.pub`` (PEM).

    Returns (private path, public path, fingerprint).
    """
    ed25519, serialization, _ = _crypto()
    priv_path = Path(private_path)
    pub_path = priv_path.with_name(priv_path.name + ".pub")
    for p in (priv_path, pub_path):
        if p.exists() and not overwrite:
            raise KeyError_(f"{p} exists; refusing to overwrite a key (pass --force to replace it)")
    key = ed25519.Ed25519PrivateKey.generate()
    pem = key.private_bytes(serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    pub = key.public_key().public_bytes(serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    old = os.umask(0o077)  # the private key is never readable by others, not even for a moment
    try:
        write_atomic(priv_path, pem)
    finally:
        os.umask(old)
    write_atomic(pub_path, pub)
    return priv_path, pub_path, fingerprint(_raw_public(key.public_key()))


# ---------------------------------------------------------------------------- bundle bytes


def _bundle_view(bundle) -> tuple[memoryview, str, Any]:
    """(the bundle's bytes, its path, something to close) for a path or an open reader Bundle."""
    if hasattr(bundle, "_mmap") and hasattr(bundle, "path"):
        # the bytes this Bundle serves: no window between verifying them and using them
        return memoryview(bundle._mmap()), str(bundle.path), bundle
    path = os.fspath(bundle)
    try:
        with open(path, "rb") as f:
            size = os.fstat(f.fileno()).st_size
            if size < L.HEADER_SIZE:
                raise SignatureError(f"{path}: {size} bytes, too short to be a bundle")
            mm = mmap.mmap(f.fileno(), size, access=mmap.ACCESS_READ)
    except FileNotFoundError:
        raise SignatureError(f"{path}: no such file") from None
    except OSError as exc:
        raise SignatureError(f"{path}: cannot read: {exc.strerror or exc}") from None
    return memoryview(mm), path, mm


def _digest(view: memoryview, owner: Any = None) -> bytes:
    """SHA-256 of the view; the mapped pages of each hashed chunk are dropped again, so hashing a
    large bundle does not leave it resident in the process (the reader's ``_release_pages``)."""
    h = hashlib.sha256()
    release = getattr(owner, "_release_pages", None)
    for i in range(0, len(view), _HASH_CHUNK):
        h.update(view[i : i + _HASH_CHUNK])
        if release is not None:
            release(i, min(_HASH_CHUNK, len(view) - i))
    return h.digest()


def _message(fields: bytes, header: bytes) -> bytes:
    return DOMAIN + fields[:SIGNED_PREFIX] + header


def sign_bundle(bundle_path: Union[str, "os.PathLike[str]"], key: KeySource) -> SignatureInfo:
    """Sign the bundle at ``bundle_path`` with an Ed25519 private key; writes ``<bundle>.sig`` atomically."""
    from .reader import open_bundle

    priv = load_private_key(key)
    with open_bundle(bundle_path) as b:  # refuse to sign what is not a readable bundle
        view, path, owner = _bundle_view(b)
        try:
            header = bytes(view[: L.HEADER_SIZE])
            digest = _digest(view, owner)
            size = len(view)
        finally:
            view.release()
    pub = _raw_public(priv.public_key())
    unsigned = SIG_STRUCT.pack(SIG_MAGIC, SIG_VERSION, ALG_ED25519, 0, pub, digest, size, bytes(64))
    signature = priv.sign(_message(unsigned, header))
    data = SIG_STRUCT.pack(SIG_MAGIC, SIG_VERSION, ALG_ED25519, 0, pub, digest, size, signature)
    sig_path = signature_path(path)
    write_atomic(sig_path, data)
    return SignatureInfo(str(sig_path), pub, digest.hex(), size, signature)


def read_signature(bundle_path: Union[str, "os.PathLike[str]"]) -> Optional[SignatureInfo]:
    """The signature file of a bundle (unverified), or None when there is none."""
    sig_path = signature_path(bundle_path)
    try:
        st = sig_path.stat()
    except FileNotFoundError:
        return None
    except OSError as exc:
        raise SignatureError(f"cannot read signature {sig_path}: {exc.strerror or exc}") from None
    if not stat.S_ISREG(st.st_mode):  # a directory or a FIFO (reading one could block) is no signature
        raise SignatureError(f"signature {sig_path} is not a regular file")
    if st.st_size != SIG_SIZE:
        raise SignatureError(f"signature {sig_path} is {st.st_size} bytes, expected {SIG_SIZE}: not a vforest signature")
    try:
        data = sig_path.read_bytes()
    except OSError as exc:
        raise SignatureError(f"cannot read signature {sig_path}: {exc.strerror or exc}") from None
    if len(data) != SIG_SIZE:
        raise SignatureError(f"signature {sig_path} changed while it was read")
    magic, version, alg, reserved, pub, digest, size, signature = SIG_STRUCT.unpack(data)
    if magic != SIG_MAGIC:
        raise SignatureError(f"{sig_path} is not a vforest signature file (magic {magic!r})")
    if version != SIG_VERSION or alg != ALG_ED25519 or reserved != 0:
        raise SignatureError(f"signature {sig_path}: version {version} / algorithm {alg} not supported (this reader: {SIG_VERSION} / Ed25519)")
    return SignatureInfo(str(sig_path), pub, digest.hex(), size, signature)


def verify_bundle(bundle, trusted_keys: Iterable[KeySource]) -> SignatureInfo:
    """Check that ``bundle`` (a path or an open reader Bundle) is signed by one of ``trusted_keys``.

    Returns the signature; raises :class:`UnsignedBundleError`, :class:`UntrustedSignerError`,
    :class:`BadSignatureError` (bytes changed since signing) or :class:`SignatureError`.
    """
    _, _, InvalidSignature = _crypto()
    if isinstance(trusted_keys, (str, bytes, bytearray, os.PathLike)):
        trusted_keys = [trusted_keys]
    try:
        sources = list(trusted_keys)
    except TypeError:
        raise KeyError_(f"trusted_keys must be a key or an iterable of keys, got {type(trusted_keys).__name__}") from None
    keys = [load_public_key(k) for k in sources]
    if not keys:
        raise SignatureError("trusted_keys is empty: give at least one public key (or None to skip verification)")
    view, path, owned = _bundle_view(bundle)
    try:
        info = read_signature(path)
        if info is None:
            raise UnsignedBundleError(f"{path} is not signed (no {signature_path(path).name}) but trusted keys were given")
        trusted = {_raw_public(k): k for k in keys}
        key = trusted.get(info.public_key)
        if key is None:
            raise UntrustedSignerError(f"{path} is signed by {info.fingerprint}, which is not one of the {len(keys)} trusted key(s)")
        fields = SIG_STRUCT.pack(SIG_MAGIC, SIG_VERSION, ALG_ED25519, 0, info.public_key,
                                 bytes.fromhex(info.bundle_sha256), info.bundle_size, bytes(64))
        try:
            key.verify(info.signature, _message(fields, bytes(view[: L.HEADER_SIZE])))
        except InvalidSignature:
            raise BadSignatureError(
                f"{path}: the signature of {info.fingerprint} does not verify: the bundle's header or the "
                f"signature file changed since it was signed"
            ) from None
        if len(view) != info.bundle_size or not hmac.compare_digest(_digest(view, owned), bytes.fromhex(info.bundle_sha256)):
            raise BadSignatureError(f"{path}: the bundle's bytes changed since it was signed by {info.fingerprint}")
        return info
    finally:
        view.release()
        if isinstance(owned, mmap.mmap):  # mapped here for a path (a reader Bundle stays open)
            owned.close()


def _line(exc: BaseException) -> str:
    text = str(exc).strip()
    return (text.splitlines()[0] if text else type(exc).__name__)[:200]


# ------------------------------------------------------------------------------------------ CLI


def _keygen(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="vforest keygen", description="Make an Ed25519 key pair for signing bundles.")
    ap.add_argument("key", metavar="KEY", help="private key file to write (PEM, mode 0600); the public key goes to KEY.pub")
    ap.add_argument("--force", action="store_true", help="replace existing key files")
    args = ap.parse_args(argv)
    priv, pub, fp = generate_key_pair(args.key, overwrite=args.force)
    print(f"private key  {priv}  (keep it secret; sign with: vforest sign BUNDLE --key {priv})")
    print(f"public key   {pub}  (ship it with the app: Index.open(path, trusted_keys=[{str(pub)!r}]))")
    print(f"fingerprint  {fp}")
    return 0


def _sign(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="vforest sign", description="Sign a bundle with an Ed25519 key: writes BUNDLE.sig.")
    ap.add_argument("bundle", metavar="BUNDLE", help="the bundle (.vfb) to sign")
    ap.add_argument("--key", required=True, metavar="KEY", help="Ed25519 private key (PEM PKCS#8 from `vforest keygen`, or OpenSSH)")
    args = ap.parse_args(argv)
    info = sign_bundle(args.bundle, args.key)
    print(f"signed {args.bundle} -> {info.path}  signer {info.fingerprint}  sha256 {info.bundle_sha256[:16]}...")
    return 0


def _verify(argv: list[str]) -> int:
    ap = argparse.ArgumentParser(prog="vforest verify", description="Check that a bundle is signed by a trusted key.")
    ap.add_argument("bundle", metavar="BUNDLE")
    ap.add_argument("--key", required=True, action="append", metavar="PUB", help="trusted public key file (repeatable)")
    args = ap.parse_args(argv)
    info = verify_bundle(args.bundle, args.key)
    print(f"{args.bundle}: signature ok, signer {info.fingerprint}")
    return 0


def main(argv: Optional[list[str]] = None) -> int:
    """``vforest keygen|sign|verify ...`` (the first argument names the command)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    commands = {"keygen": _keygen, "sign": _sign, "verify": _verify}
    if not argv or argv[0] not in commands:
        print("usage: vforest keygen KEY | vforest sign BUNDLE --key KEY | vforest verify BUNDLE --key PUB", file=sys.stderr)
        return 2
    return commands[argv[0]](argv[1:])


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
