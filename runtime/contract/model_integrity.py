"""Model integrity: a digest over the weights *and* the metadata, an optional pin, an optional Ed25519 signature.

Digest versions (``digest_version`` in the ``hdlrm`` metadata):

* **1** (legacy, models exported before this module): ``weights_sha256`` = sha256 of the serialized GraphProto
  only. The metadata (action table, control period, scan/state specs) is not covered: editing it goes
  unnoticed. The runtime refuses such a model unless ``[model] allow_legacy_digest = true``; re-stamp it
  instead (no retraining, weights byte-identical): ``hdlrm-export --restamp MODEL``.
* **2**: ``model_sha256`` = sha256 of ``DIGEST_DOMAIN`` + every top-level ModelProto field except
  ``metadata_props`` (field 14), raw bytes in file order (graph, opset imports, IR version, functions: all
  that decides what ONNX Runtime executes) + ``\\n`` + the canonical metadata JSON (:func:`canonical_metadata`:
  the ``hdlrm`` object without the two digest fields, keys sorted, no whitespace, ASCII). Changing one
  action, the control period or any spec changes it. ``weights_sha256`` is still written (and checked).

A digest detects edits, not an attacker (who can recompute it). For that: pin the expected ``model_sha256``
in the config (``[model] pinned_sha256``) or sign the model file with Ed25519 (``<model>.sig`` beside it, 64
raw signature bytes over the whole file; ``[model] public_key`` = PEM public key; then a missing or bad
signature refuses the model). Signing: ``hdlrm-sign MODEL --key signing.pem`` or OpenSSL 3::

    openssl genpkey -algorithm ed25519 -out signing.pem
    openssl pkey -in signing.pem -pubout -out signing.pub.pem
    openssl pkeyutl -sign -inkey signing.pem -rawin -in policy.onnx -out policy.onnx.sig

``cryptography`` (extra ``hdlrm[secure]``) is imported only inside the signature functions.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from hdlrm.runtime.cli_common import add_common_arguments, configure_logging
from hdlrm.runtime.contract.errors import ModelError, one_line
from hdlrm.runtime.contract.model_meta import top_level_fields

DIGEST_VERSION = 2
DIGEST_DOMAIN = b"hdlrm-model-sha256-v2\n"
#: metadata keys left out of the canonical form (they hold the digests themselves)
DIGEST_KEYS = ("weights_sha256", "model_sha256")
SIGNATURE_SUFFIX = ".sig"
_METADATA_PROPS_FIELD = 14


class IntegrityError(ModelError):
    """The model's digest, pin or signature does not check out (exit 2 at start-up). One line."""


def executable_bytes(model_bytes: bytes) -> bytes:
    """Every top-level ModelProto field except metadata_props, raw, in file order."""
    return b"".join(model_bytes[s:e] for f, _, s, _, e in top_level_fields(model_bytes, IntegrityError)
                    if f != _METADATA_PROPS_FIELD)


def canonical_metadata(meta_json: str | dict[str, Any]) -> bytes:
    """The ``hdlrm`` metadata object without its digest fields, in one canonical byte form."""
    d = json.loads(meta_json) if isinstance(meta_json, str) else dict(meta_json)
    if not isinstance(d, dict):
        raise IntegrityError("metadata is not a JSON object")
    for k in DIGEST_KEYS:
        d.pop(k, None)
    try:
        text = json.dumps(d, sort_keys=True, separators=(",", ":"), ensure_ascii=True, allow_nan=False)
    except ValueError as e:  # NaN / inf in the metadata
        raise IntegrityError(f"metadata cannot be canonicalised: {e}") from None
    return text.encode("ascii")


def model_sha256(model_bytes: bytes, meta_json: str | dict[str, Any]) -> str:
    """Digest version 2 of a model file and its ``hdlrm`` metadata (see the module docstring)."""
    h = hashlib.sha256(DIGEST_DOMAIN)
    h.update(executable_bytes(model_bytes))
    h.update(b"\n")
    h.update(canonical_metadata(meta_json))
    return h.hexdigest()


def stamp(model_bytes: bytes, meta: Any) -> Any:
    """``meta`` (a PolicyMetadata) with both digests of ``model_bytes`` (a serialized model whose
    metadata_props are about to be replaced by ``meta.to_json()``), digest_version 2."""
    from dataclasses import replace

    from hdlrm.runtime.contract.model_meta import weights_sha256

    meta = replace(meta, weights_sha256=weights_sha256(model_bytes), digest_version=DIGEST_VERSION, model_sha256="")
    return replace(meta, model_sha256=model_sha256(model_bytes, meta.to_json()))


# --- Ed25519 signatures ----------------------------------------------------------------------------------


def signature_path(model: str | Path) -> Path:
    return Path(str(model) + SIGNATURE_SUFFIX)


def verify_signature(model_bytes: bytes, signature: bytes, public_key_pem: bytes, what: str) -> None:
    """Raise IntegrityError unless ``signature`` is a valid Ed25519 signature of ``model_bytes``."""
    try:
        from cryptography.exceptions import InvalidSignature
        from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PublicKey
        from cryptography.hazmat.primitives.serialization import load_pem_public_key
    except ImportError:
        raise IntegrityError(
            f"{what}: a model signature is configured but the 'cryptography' package is missing "
            "(pip install 'hdlrm[secure]')"
        ) from None
    try:
        key = load_pem_public_key(public_key_pem)
    except (ValueError, TypeError) as e:
        raise IntegrityError(f"{what}: public key is not a PEM public key ({type(e).__name__})") from None
    if not isinstance(key, Ed25519PublicKey):
        raise IntegrityError(f"{what}: public key is {type(key).__name__}, not Ed25519")
    if len(signature) != 64:
        raise IntegrityError(f"{what}: signature is {len(signature)} bytes, an Ed25519 signature has 64")
    try:
        key.verify(signature, model_bytes)
    except InvalidSignature:
        raise IntegrityError(f"{what}: Ed25519 signature does not match the model file") from None


def sign_model(model: str | Path, private_key: str | Path) -> Path:
    """Write ``<model>.sig``: the Ed25519 signature of the model file's bytes. Returns its path."""
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey
    from cryptography.hazmat.primitives.serialization import load_pem_private_key

    data = Path(model).read_bytes()
    check_is_onnx(data, str(model))
    try:
        key = load_pem_private_key(Path(private_key).read_bytes(), password=None)
    except (ValueError, TypeError) as e:  # the library's text names neither the file nor what it wanted
        raise IntegrityError(f"--key {private_key} is not an unencrypted PEM private key "
                             f"({one_line(e, 120)})") from None
    if not isinstance(key, Ed25519PrivateKey):
        raise IntegrityError(f"{private_key}: not an Ed25519 private key")
    out = signature_path(model)
    out.write_bytes(key.sign(data))
    return out


_GRAPH_FIELD = 7


def check_is_onnx(data: bytes, what: str) -> None:
    """Raise IntegrityError unless ``data`` parses as a protobuf with an ONNX graph: a signature over an
    empty file, a checkpoint or a config is a signed mistake (hdlrm-sign signed all of them)."""
    if not data:
        raise IntegrityError(f"{what} is empty, not an ONNX model")
    try:
        fields = {f for f, *_ in top_level_fields(data, IntegrityError)}
    except IntegrityError as e:
        raise IntegrityError(f"{what} is not an ONNX model ({e})") from None
    if _GRAPH_FIELD not in fields:
        raise IntegrityError(f"{what} is not an ONNX model (no graph)")


def generate_keypair(private_out: str | Path, public_out: str | Path) -> None:
    """A new Ed25519 key pair as PEM files (private: PKCS#8, unencrypted -- keep it off the robot)."""
    from cryptography.hazmat.primitives import serialization
    from cryptography.hazmat.primitives.asymmetric.ed25519 import Ed25519PrivateKey

    priv, pub = Path(private_out), Path(public_out)
    if priv.resolve() == pub.resolve():
        raise IntegrityError(f"--generate: the private and the public key would both be {priv}")
    for p in (priv, pub):  # an existing key may be the one every robot trusts: never replaced silently
        if p.exists():
            raise IntegrityError(f"--generate: {p} already exists (remove it first to make a new key pair)")
    key = Ed25519PrivateKey.generate()
    private_pem = key.private_bytes(
        serialization.Encoding.PEM, serialization.PrivateFormat.PKCS8, serialization.NoEncryption())
    public_pem = key.public_key().public_bytes(
        serialization.Encoding.PEM, serialization.PublicFormat.SubjectPublicKeyInfo)
    # the private key readable by its owner only (it was 0644 under the usual umask), created, never truncated
    fd = os.open(priv, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(private_pem)
    try:
        with open(pub, "xb") as f:
            f.write(public_pem)
    except OSError:
        priv.unlink()  # no half pair: a private key whose public half was never written
        raise


# --- the start-up check ----------------------------------------------------------------------------------


def check_model_integrity(
    policy: Any,
    *,
    allow_legacy_digest: bool = False,
    pinned_sha256: str = "",
    public_key: str = "",
) -> None:
    """The CLI's check of a loaded OnnxPolicy against ``[model]`` (raises IntegrityError -> exit 2).

    The digests themselves were checked while loading (OnnxPolicy); here: the digest version policy, the
    pin, and the signature of the very bytes that were loaded (compared by their sha256)."""
    name = str(getattr(policy, "path", "model"))
    version = int(getattr(policy.meta, "digest_version", 1))
    if version < DIGEST_VERSION and not allow_legacy_digest:
        raise IntegrityError(
            f"{name}: digest version {version} covers the weights only, not the metadata; re-stamp it "
            f"(hdlrm-export --restamp {name}) or set [model] allow_legacy_digest = true"
        )
    if pinned_sha256:
        got = str(getattr(policy, "model_sha256", "") or "")
        if not got:
            raise IntegrityError(
                f"{name}: [model] pinned_sha256 is set but the model has no model_sha256 (re-stamp it)"
            )
        if got.lower() != pinned_sha256.strip().lower():
            raise IntegrityError(f"{name}: model_sha256 {got[:12]}... is not the pinned {pinned_sha256[:12]}...")
    if public_key:
        sig = signature_path(name)
        try:
            signature = sig.read_bytes()
        except OSError:
            raise IntegrityError(f"{name}: [model] public_key is set but there is no signature file {sig}") from None
        try:
            pem = Path(public_key).read_bytes()
        except OSError as e:
            raise IntegrityError(f"cannot read [model] public_key {public_key}: {e.strerror or e}") from None
        data = Path(name).read_bytes()
        if hashlib.sha256(data).hexdigest() != getattr(policy, "file_sha256", None):
            raise IntegrityError(f"{name}: the model file changed after it was loaded")
        verify_signature(data, signature, pem, name)


def main(argv: Sequence[str] | None = None) -> int:
    """``hdlrm-sign``: sign a model file (or make a key pair)."""
    p = argparse.ArgumentParser(prog="hdlrm-sign", description="Ed25519-sign an HDLRM policy.onnx (writes MODEL.sig)")
    p.add_argument("model", nargs="?", help="model file to sign")
    p.add_argument("--key", help="Ed25519 private key (PEM)")
    p.add_argument("--generate", nargs=2, metavar=("PRIVATE_PEM", "PUBLIC_PEM"), help="write a new key pair")
    add_common_arguments(p)
    args = p.parse_args(argv)
    configure_logging(args, default="warning")
    try:
        if args.generate:
            generate_keypair(*args.generate)
            print(f"wrote {args.generate[0]} (private, keep off the robot) and {args.generate[1]} (public)")
        if args.model:
            if not args.key:
                p.error("--key is required to sign")
            print(f"wrote {sign_model(args.model, args.key)}")
        elif not args.generate:
            p.error("give a model to sign or --generate")
    except (OSError, ValueError, ModelError, ImportError) as e:
        print(f"hdlrm-sign: error: {one_line(e)}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":  # pragma: no cover
    raise SystemExit(main())
