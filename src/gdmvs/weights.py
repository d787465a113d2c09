"""Weights files: safetensors with metadata, strict checks, checkpoint conversion.

A gdmvs weights file is a safetensors file whose metadata holds:

* ``format``: ``"gdmvs"``;
* ``format_version``: an integer, :data:`FORMAT_VERSION` for files written now;
* ``gdmvs_version``: the version that wrote it;
* ``config``: the full :class:`~gdmvs.config.ModelConfig` as JSON;
* ``provenance``: free-form JSON (training data, steps, ...).

No pickle is ever loaded, except by :func:`convert_checkpoint`, which reads a
PyTorch checkpoint with ``torch.load(weights_only=True)``.
"""

from __future__ import annotations

import json
import os
import struct
from collections.abc import Mapping
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from gdmvs._version import __version__
from gdmvs.config import ModelConfig
from gdmvs.errors import WeightsError
from gdmvs.io._atomic import atomic_write
from gdmvs.model import GDPoseMVS

__all__ = [
    "BUNDLED_WEIGHTS",
    "FORMAT_VERSION",
    "bundled_weights_path",
    "convert_checkpoint",
    "load_model",
    "read_metadata",
    "save_model",
    "save_state",
    "write_safetensors",
]

FORMAT_VERSION = 1
BUNDLED_WEIGHTS = "gdmvs-small-synthetic.safetensors"
_PREFIXES = ("module.", "_orig_mod.")


def bundled_weights_path() -> Path:
    """Path of the weights shipped inside the package.

    Raises:
        WeightsError: this installation carries no bundled weights.
    """
    path = Path(str(resources.files("gdmvs") / "weights" / BUNDLED_WEIGHTS))
    if not path.is_file():
        raise WeightsError(
            f"no bundled weights in this installation (looked for {path}); "
            "pass weights='model.safetensors' or train some with `gdmvs train`"
        )
    return path


def write_safetensors(
    tensors: dict[str, torch.Tensor], path: Path, metadata: dict[str, str]
) -> None:
    """Write a safetensors file atomically, with the usual file permissions.

    ``safetensors`` creates its files with mode ``0o600``; the file is made
    readable like any other output (``0o644``) before it is moved into place.
    """
    with atomic_write(path) as tmp:
        save_file(tensors, str(tmp), metadata=metadata)
        os.chmod(tmp, 0o644)


def save_state(
    state: Mapping[str, torch.Tensor],
    config: ModelConfig,
    path: str | os.PathLike[str],
    metadata: Mapping[str, Any] | None = None,
    dtype: torch.dtype | None = None,
) -> Path:
    """Write a state dict and its config as a gdmvs weights file, atomically.

    Args:
        state: parameter and buffer tensors by name.
        config: the model's configuration.
        path: destination ``.safetensors``.
        metadata: provenance, stored as JSON.
        dtype: store floating tensors in this dtype (e.g. ``torch.float16``).

    Returns:
        The path written.
    """
    tensors: dict[str, torch.Tensor] = {}
    for name, t in state.items():
        t = t.detach().cpu()
        if dtype is not None and t.is_floating_point():
            t = t.to(dtype)
        tensors[_strip(name)] = t.contiguous()
    meta = {
        "format": "gdmvs",
        "format_version": str(FORMAT_VERSION),
        "gdmvs_version": __version__,
        "config": config.to_json(),
        "provenance": json.dumps(dict(metadata or {}), sort_keys=True, default=str),
    }
    out = Path(path)
    write_safetensors(tensors, out, meta)
    return out


def save_model(
    model: GDPoseMVS,
    path: str | os.PathLike[str],
    metadata: Mapping[str, Any] | None = None,
    dtype: torch.dtype | None = None,
) -> Path:
    """Save a model's weights, config and provenance to a safetensors file.

    Args:
        model: the network.
        path: destination ``.safetensors``.
        metadata: provenance (training data, steps, ...), stored as JSON.
        dtype: store floating tensors in this dtype (``torch.float16`` halves the size).

    Returns:
        The path written.

    Example:
        >>> import tempfile, pathlib
        >>> from gdmvs.config import preset
        >>> net = GDPoseMVS(preset("small"))
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "m.safetensors"
        >>> _ = save_model(net, path, metadata={"steps": 0})
        >>> read_metadata(path)["provenance"]
        {'steps': 0}
    """
    return save_state(model.state_dict(), model.config, path, metadata, dtype)


def _strip(name: str) -> str:
    changed = True
    while changed:
        changed = False
        for p in _PREFIXES:
            if name.startswith(p):
                name, changed = name[len(p) :], True
    return name


def _check_file(path: Path) -> None:
    if not path.is_file():
        raise WeightsError(f"{path}: no such file")
    size = path.stat().st_size
    with path.open("rb") as f:
        head = f.read(9)
    pickled = WeightsError(
        f"{path}: this is a pickled PyTorch checkpoint, not safetensors; gdmvs never unpickles "
        f"weights. Convert it once with `gdmvs convert {path} OUT.safetensors`"
    )
    if head[:2] == b"PK":  # torch.save's zip container
        raise pickled
    if len(head) < 9:
        raise WeightsError(f"{path}: not a safetensors file (only {size} bytes)")
    # safetensors: an 8-byte little-endian header length, then a JSON header.
    (n,) = struct.unpack("<Q", head[:8])
    if n > size - 8 or head[8:9] != b"{":
        if head[:1] == b"\x80":  # a bare pickle (protocol >= 2)
            raise pickled
        raise WeightsError(
            f"{path}: truncated or not safetensors (header says {n} bytes, file has {size - 8})"
        )


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """Read and check a weights file's metadata.

    Args:
        path: a gdmvs ``.safetensors`` file.

    Returns:
        A dict with ``format_version`` (int), ``gdmvs_version``, ``config``
        (:class:`ModelConfig`) and ``provenance`` (dict).

    Raises:
        WeightsError: not a gdmvs weights file, a newer format, bad metadata.
    """
    p = Path(path)
    _check_file(p)
    try:
        from safetensors import safe_open

        with safe_open(str(p), framework="pt") as f:
            meta = f.metadata() or {}
    except (SafetensorError, OSError, ValueError) as e:
        raise WeightsError(f"{p}: not a readable safetensors file ({e})") from None
    if meta.get("format") != "gdmvs" or "config" not in meta:
        raise WeightsError(
            f"{p}: a safetensors file without gdmvs metadata (format/config missing)"
        )
    try:
        version = int(meta.get("format_version", "0"))
    except ValueError:
        raise WeightsError(f"{p}: bad format_version {meta.get('format_version')!r}") from None
    if version > FORMAT_VERSION:
        raise WeightsError(
            f"{p}: format version {version} is newer than this gdmvs reads ({FORMAT_VERSION}); "
            "upgrade gdmvs"
        )
    try:
        config = ModelConfig.from_json(meta["config"])
        provenance = json.loads(meta.get("provenance", "{}"))
    except (ValueError, TypeError) as e:
        raise WeightsError(f"{p}: bad config metadata ({e})") from None
    return {
        "format_version": version,
        "gdmvs_version": meta.get("gdmvs_version", "unknown"),
        "config": config,
        "provenance": provenance,
    }


def load_model(
    path: str | os.PathLike[str] | None = None, device: str | torch.device | None = None
) -> GDPoseMVS:
    """Build the network described by a weights file and load its weights, strictly.

    Args:
        path: a gdmvs ``.safetensors`` file; ``None`` loads the bundled weights.
        device: where to put the model (default CPU).

    Returns:
        The model in eval mode, in float32.

    Raises:
        WeightsError: with every missing, unexpected and shape-mismatched
            tensor named, or why the file is unreadable.
    """
    p = bundled_weights_path() if path is None else Path(path)
    meta = read_metadata(p)
    try:
        # Files written by other tools may carry DDP / torch.compile prefixes.
        tensors = {_strip(k): v for k, v in load_file(str(p)).items()}
    except (SafetensorError, OSError) as e:
        raise WeightsError(f"{p}: cannot read tensors ({e})") from None
    model = GDPoseMVS(meta["config"])
    want = model.state_dict()
    missing = sorted(set(want) - set(tensors))
    unexpected = sorted(set(tensors) - set(want))
    mismatched = sorted(
        f"{k}: file {tuple(tensors[k].shape)} vs model {tuple(want[k].shape)}"
        for k in set(want) & set(tensors)
        if tensors[k].shape != want[k].shape
    )
    problems = []
    if missing:
        problems.append(f"missing tensors: {', '.join(missing)}")
    if unexpected:
        problems.append(f"unexpected tensors: {', '.join(unexpected)}")
    if mismatched:
        problems.append(f"shape mismatches: {'; '.join(mismatched)}")
    if problems:
        raise WeightsError(f"{p}: does not match its config: " + " | ".join(problems))
    model.load_state_dict({k: v.to(want[k].dtype) for k, v in tensors.items()})
    return model.to(device or "cpu").eval()


def convert_checkpoint(
    src: str | os.PathLike[str],
    dst: str | os.PathLike[str],
    config: ModelConfig | None = None,
    metadata: Mapping[str, Any] | None = None,
) -> Path:
    """Convert a PyTorch checkpoint to a gdmvs safetensors file.

    The checkpoint is read with ``torch.load(weights_only=True)`` (no code
    runs); its state dict is taken from a ``"model"`` or ``"state_dict"`` entry
    or the top level; ``module.`` and ``_orig_mod.`` prefixes (DDP,
    ``torch.compile``) are stripped. The result is checked by loading it.

    Args:
        src: the ``.pth`` / ``.pt`` / ``.ckpt`` file.
        dst: the ``.safetensors`` to write.
        config: the architecture; defaults to a ``"config"`` dict in the
            checkpoint, else ``ModelConfig()``.
        metadata: provenance for the new file.

    Returns:
        The path written.
    """
    try:
        ckpt = torch.load(str(src), map_location="cpu", weights_only=True)
    except Exception as e:  # torch raises several types for bad files
        raise WeightsError(
            f"{src}: cannot read as a weights-only PyTorch checkpoint ({e})"
        ) from None
    if not isinstance(ckpt, dict):
        raise WeightsError(f"{src}: expected a dict checkpoint, got {type(ckpt).__name__}")
    state = ckpt.get("model", ckpt.get("state_dict", ckpt))
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise WeightsError(f"{src}: found no state dict of tensors")
    if config is None:
        raw = ckpt.get("config")
        config = ModelConfig.from_dict(raw) if isinstance(raw, dict) else ModelConfig()
    prov = {"converted_from": Path(src).name, **dict(metadata or {})}
    out = save_state(state, config, dst, prov)
    try:
        load_model(out)
    except WeightsError:
        out.unlink(missing_ok=True)
        raise
    return out
