"""Weights files: round trips, metadata, and a precise error for every broken file."""

from __future__ import annotations

import subprocess
import sys

import pytest
import torch
from safetensors.torch import save_file

import gdmvs
from _tiny import TINY
from gdmvs import GDPoseMVS, WeightsError, load_model, save_model
from gdmvs.cli import main
from gdmvs.config import ModelConfig
from gdmvs.weights import (
    FORMAT_VERSION,
    bundled_weights_path,
    convert_checkpoint,
    read_metadata,
    save_state,
)


@pytest.fixture
def net() -> GDPoseMVS:
    torch.manual_seed(0)
    return GDPoseMVS(TINY).eval()


def same(a: GDPoseMVS, b: GDPoseMVS) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_round_trip_with_metadata(net, tmp_path):
    path = save_model(net, tmp_path / "m.safetensors", metadata={"data": "synthetic", "steps": 12})
    meta = read_metadata(path)
    assert meta["format_version"] == FORMAT_VERSION
    assert meta["gdmvs_version"] == gdmvs.__version__
    assert meta["config"] == TINY
    assert meta["provenance"] == {"data": "synthetic", "steps": 12}
    loaded = load_model(path)
    assert same(net, loaded) and not loaded.training
    assert (path.stat().st_mode & 0o777) == 0o644


def test_fp16_storage_loads_as_float32(net, tmp_path):
    path = save_model(net, tmp_path / "h.safetensors", dtype=torch.float16)
    loaded = load_model(path)
    p = next(loaded.parameters())
    assert p.dtype == torch.float32
    ref = dict(net.named_parameters())
    for name, q in loaded.named_parameters():
        assert torch.allclose(q, ref[name].half().float())


def test_missing_unexpected_and_mismatched_tensors_are_named(net, tmp_path):
    state = dict(net.state_dict())
    del state["fnet.stem.0.weight"]
    state["extra.weight"] = torch.zeros(3)
    state["fine.update.head.2.bias"] = torch.zeros(7)
    path = save_state(state, TINY, tmp_path / "bad.safetensors")
    with pytest.raises(WeightsError) as info:
        load_model(path)
    msg = str(info.value)
    assert "missing tensors: fnet.stem.0.weight" in msg
    assert "unexpected tensors: extra.weight" in msg
    assert "fine.update.head.2.bias: file (7,) vs model (2,)" in msg


def test_newer_format_version_is_refused(net, tmp_path):
    path = tmp_path / "new.safetensors"
    meta = {"format": "gdmvs", "format_version": str(FORMAT_VERSION + 1), "config": TINY.to_json()}
    save_file({k: v.contiguous() for k, v in net.state_dict().items()}, str(path), metadata=meta)
    with pytest.raises(WeightsError, match="newer than this gdmvs reads"):
        load_model(path)


def test_a_header_length_starting_with_byte_0x80_is_not_taken_for_a_pickle(net, tmp_path):
    for pad in range(256):
        path = save_model(net, tmp_path / "m.safetensors", metadata={"pad": "x" * pad})
        if path.read_bytes()[:1] == b"\x80":
            break
    assert path.read_bytes()[:1] == b"\x80"
    assert same(load_model(path), net)
    bare = tmp_path / "bare.pkl"
    import pickle

    bare.write_bytes(pickle.dumps({"w": [1.0, 2.0]}, protocol=4))
    with pytest.raises(WeightsError, match="gdmvs convert"):
        load_model(bare)


def test_pickled_checkpoint_is_refused_with_a_pointer_to_convert(net, tmp_path):
    path = tmp_path / "model.pth"
    torch.save(net.state_dict(), path)
    with pytest.raises(WeightsError, match="gdmvs convert"):
        load_model(path)


def test_truncated_and_foreign_files(net, tmp_path):
    path = save_model(net, tmp_path / "m.safetensors")
    data = path.read_bytes()
    cut = tmp_path / "cut.safetensors"
    cut.write_bytes(data[: len(data) // 2])
    with pytest.raises(WeightsError):
        load_model(cut)
    head = tmp_path / "head.safetensors"
    head.write_bytes(data[:100])
    with pytest.raises(WeightsError, match="truncated"):
        load_model(head)
    plain = tmp_path / "plain.safetensors"
    save_file({"a": torch.zeros(2)}, str(plain))
    with pytest.raises(WeightsError, match="without gdmvs metadata"):
        load_model(plain)
    with pytest.raises(WeightsError, match="no such file"):
        load_model(tmp_path / "absent.safetensors")
    tiny = tmp_path / "tiny.safetensors"
    tiny.write_bytes(b"abc")
    with pytest.raises(WeightsError, match="not a safetensors"):
        load_model(tiny)


def test_convert_strips_prefixes_and_reads_weights_only(net, tmp_path):
    src = tmp_path / "ckpt.pth"
    state = {f"module._orig_mod.{k}": v for k, v in net.state_dict().items()}
    torch.save({"model": state, "config": TINY.to_dict(), "epoch": 3}, src)
    dst = convert_checkpoint(src, tmp_path / "out.safetensors")
    assert same(load_model(dst), net)
    assert read_metadata(dst)["provenance"]["converted_from"] == "ckpt.pth"


def test_convert_refuses_code_in_a_pickle(tmp_path):
    class Evil:
        def __reduce__(self):
            return (print, ("pwned",))

    src = tmp_path / "evil.pth"
    torch.save({"model": Evil()}, src)
    with pytest.raises(WeightsError, match="weights-only"):
        convert_checkpoint(src, tmp_path / "out.safetensors")
    assert not (tmp_path / "out.safetensors").exists()


def test_cli_convert_and_info(net, tmp_path, capsys):
    src = tmp_path / "ckpt.pt"
    torch.save({"state_dict": net.state_dict(), "config": TINY.to_dict()}, src)
    assert main(["convert", str(src), str(tmp_path / "c.safetensors")]) == 0
    assert main(["info", str(tmp_path / "c.safetensors")]) == 0
    out = capsys.readouterr().out
    n = sum(p.numel() for p in net.parameters())
    assert f"{n:,}" in out and "format version:  1" in out
    assert ModelConfig.from_json(out.split("config:")[1].splitlines()[0]) == TINY
    assert main(["info", str(src)]) == 2
    assert "gdmvs convert" in capsys.readouterr().err


def test_bundled_weights_ship_with_the_package():
    path = bundled_weights_path()
    assert path.stat().st_size < 25 * 2**20
    model = load_model()
    assert isinstance(model, GDPoseMVS)
    assert read_metadata(path)["provenance"]


def test_cli_output_into_a_closed_pipe_ends_quietly():
    # `gdmvs info | head`: the reader is gone before the command writes.
    proc = subprocess.Popen(
        [sys.executable, "-m", "gdmvs", "info"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
    )
    assert proc.stdout is not None and proc.stderr is not None
    proc.stdout.close()
    err = proc.stderr.read().decode()
    assert proc.wait(timeout=120) == 141, err
    assert "Traceback" not in err and "BrokenPipeError" not in err, err
