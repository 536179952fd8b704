"""Model files: round trip, content versions, and clear errors for every bad file."""

from __future__ import annotations

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

from prediction_server.inference import Model, entropy
from prediction_server.modelfile import ModelFileError, ModelSpec, load_model, save_model
from prediction_server.networks import NETWORKS, build_network


@pytest.mark.parametrize("network", sorted(NETWORKS))
def test_round_trip_and_version(tmp_path: Path, network: str) -> None:
    torch.manual_seed(0)
    spec = ModelSpec(network, training={"note": "test"})
    module = spec.build()
    version = save_model(tmp_path / "m.safetensors", module, spec)
    loaded, loaded_spec, loaded_version = load_model(tmp_path / "m.safetensors")
    assert loaded_version == version and len(version) == 12
    assert loaded_spec.network == network and loaded_spec.training == {"note": "test"}
    for key, value in module.state_dict().items():
        torch.testing.assert_close(loaded.state_dict()[key], value)
    # a different model has a different version, the same bytes the same
    torch.manual_seed(1)
    assert save_model(tmp_path / "n.safetensors", spec.build(), spec) != version
    assert save_model(tmp_path / "o.safetensors", module, spec) == version


def test_half_precision_weights_load_and_predict_alike(tmp_path: Path) -> None:
    spec = ModelSpec("small_cnn")
    module = spec.build()
    save_model(tmp_path / "full.safetensors", module, spec)
    save_model(tmp_path / "half.safetensors", module, spec, dtype="float16")
    assert (tmp_path / "half.safetensors").stat().st_size < 0.6 * (tmp_path / "full.safetensors").stat().st_size
    frames = np.random.default_rng(0).integers(0, 256, (8, 90, 120, 3), dtype=np.uint8)
    full = Model.from_file(tmp_path / "full.safetensors", "fp32").predict(frames).probs
    half = Model.from_file(tmp_path / "half.safetensors", "fp32").predict(frames).probs
    np.testing.assert_allclose(full, half, atol=2e-3)


@pytest.mark.parametrize("native", [False, True])
def test_auto_precision_is_bf16_only_where_the_cpu_has_it(monkeypatch: pytest.MonkeyPatch, native: bool) -> None:
    """`auto` (every default) is bf16 on a CPU with AMX or AVX-512 BF16 and fp32 elsewhere, where bf16 is
    emulated and many times slower; an explicit precision is kept, an unknown one refused by name."""
    from prediction_server.preprocess import resolve_precision

    for probe in ("_is_amx_tile_supported", "_is_avx512_bf16_supported"):
        monkeypatch.setattr(torch.cpu, probe, lambda: False, raising=False)
    if native:
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda: True, raising=False)
    want = "bf16" if native else "fp32"
    assert resolve_precision("auto", "cpu") == want
    assert [resolve_precision(p, "cpu") for p in ("bf16", "fp32")] == ["bf16", "fp32"]
    with pytest.raises(ValueError, match=r"precision 'fp16' is not one of \('auto', 'bf16', 'fp32'\)"):
        resolve_precision("fp16", "cpu")
    spec = ModelSpec("small_cnn")
    model = Model(spec.build(), spec, "v", "small")  # the default precision
    weights = {p.dtype for p in model.module.parameters()}
    assert model.precision == want and weights == {torch.bfloat16 if native else torch.float32}


@pytest.mark.parametrize("network", sorted(NETWORKS))
def test_bf16_inference_keeps_its_weights_in_bf16_and_answers_as_autocast_does(network: str) -> None:
    """A bf16 `Model` stores its convolutions' and linear layers' weights in bfloat16 (a recurrent network's
    memory stays fp32), and its logits and state are bit for bit those of autocast over the fp32 weights."""
    torch.manual_seed(0)
    spec = ModelSpec(network)
    module = spec.build().eval()
    reference = copy.deepcopy(module).to(memory_format=torch.channels_last)
    model = Model(module, spec, "v", network, "bf16")
    dtypes = {name: p.dtype for name, p in model.module.named_parameters()}
    assert torch.bfloat16 in dtypes.values()
    if model.state_size:
        memory = [dtype for name, dtype in dtypes.items() if not name.startswith(("features.", "head."))]
        assert memory and all(dtype == torch.float32 for dtype in memory)
    frames = np.random.default_rng(1).integers(0, 256, (5, 90, 120, 3), dtype=np.uint8)
    state = np.random.default_rng(2).normal(size=(5, model.state_size)).astype(np.float32)
    logits, next_state = model.logits(frames, state if model.state_size else None)
    x = model.preprocess(frames).contiguous(memory_format=torch.channels_last)
    with torch.inference_mode():
        with torch.autocast("cpu", dtype=torch.bfloat16):
            out = reference(x) if not model.state_size else reference.encode(x)
        if model.state_size:
            out, expected_state = reference.sequence(out.float()[:, None], torch.from_numpy(state))
            out = out[:, 0]
            assert torch.equal(torch.from_numpy(next_state), expected_state)
    assert torch.equal(logits, out.float())


def test_bad_files_are_clear_errors(tmp_path: Path) -> None:
    spec = ModelSpec("paper_cnn")
    good = tmp_path / "good.safetensors"
    save_model(good, spec.build(), spec)
    with pytest.raises(ModelFileError, match="does not exist"):
        load_model(tmp_path / "absent.safetensors")
    truncated = tmp_path / "truncated.safetensors"
    truncated.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(ModelFileError, match="truncated"):
        load_model(truncated)
    foreign = tmp_path / "foreign.safetensors"
    from safetensors.torch import save_file

    save_file({"w": torch.zeros(2)}, str(foreign))
    with pytest.raises(ModelFileError, match="not an ActiveNav model"):
        load_model(foreign)
    (tmp_path / "junk.safetensors").write_bytes(b"\x00" * 3)
    with pytest.raises(ModelFileError, match="truncated"):
        load_model(tmp_path / "junk.safetensors")
    # weights of one network under another's name
    mismatched = tmp_path / "mismatched.safetensors"
    save_model(mismatched, build_network("small_cnn"), spec)  # spec says paper_cnn
    with pytest.raises(ModelFileError, match="does not fit network 'paper_cnn'"):
        load_model(mismatched)


def test_entropy_is_natural_log() -> None:
    assert entropy(np.array([[1 / 3, 1 / 3, 1 / 3]]))[0] == pytest.approx(np.log(3))
    assert entropy(np.array([[1.0, 0.0, 0.0]]))[0] == pytest.approx(0.0, abs=1e-9)
