import json
import pickle
import re

import pytest
import torch
from conftest import build_model_dir, manifest_fields

from compdiffuser.checkpoint import (
    INVDYN_WEIGHTS,
    MANIFEST,
    PLANNER_WEIGHTS,
    ModelLoadError,
    sha256_file,
    write_model_dir,
)
from compdiffuser.networks import ChunkDenoiser, DenoiserConfig, InverseDynamics, InverseDynamicsConfig
from compdiffuser.planner import Planner


def test_round_trip_restores_every_tensor(tmp_path):
    directory = build_model_dir(tmp_path, seed=7)
    planner = Planner.load(directory)
    torch.manual_seed(7)
    reference = ChunkDenoiser(2, 16, 6, planner.manifest.denoiser_config())
    for key, value in reference.state_dict().items():
        torch.testing.assert_close(planner.denoiser.state_dict()[key], value, rtol=0, atol=0)
    manifest = json.loads((directory / MANIFEST).read_text())
    assert manifest["format_version"] == 1
    assert set(manifest["files"]) == {"planner.safetensors", "invdyn.safetensors", "card.md"}
    for name, digest in manifest["files"].items():
        assert sha256_file(directory / name) == digest


@pytest.mark.parametrize("victim", [PLANNER_WEIGHTS, INVDYN_WEIGHTS, "card.md"])
def test_tampered_file_is_refused_by_name(model_dir, victim):
    path = model_dir / victim
    blob = bytearray(path.read_bytes())
    blob[-1] ^= 0xFF
    path.write_bytes(bytes(blob))
    with pytest.raises(ModelLoadError, match=rf"{re.escape(victim)}: sha256 mismatch"):
        Planner.load(model_dir)


def test_truncated_file_is_refused(model_dir):
    path = model_dir / PLANNER_WEIGHTS
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ModelLoadError, match=r"planner\.safetensors: sha256 mismatch"):
        Planner.load(model_dir)


def test_unlisted_pickle_is_refused(model_dir):
    (model_dir / "extra.pt").write_bytes(pickle.dumps({"a": 1}))
    with pytest.raises(ModelLoadError, match=r"extra\.pt: file not listed in the manifest"):
        Planner.load(model_dir)


def test_missing_or_invalid_manifest(tmp_path, model_dir):
    with pytest.raises(ModelLoadError, match=r"no manifest\.json"):
        Planner.load(tmp_path)
    manifest = json.loads((model_dir / MANIFEST).read_text())
    manifest["format_version"] = 99
    (model_dir / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ModelLoadError, match="manifest does not match format 1"):
        Planner.load(model_dir)
    (model_dir / MANIFEST).write_text("{not json")
    with pytest.raises(ModelLoadError, match="manifest"):
        Planner.load(model_dir)


def test_weights_that_do_not_fit_the_manifest_are_refused(tmp_path):
    """Correct hashes, but the tensors belong to a wider network than the manifest describes."""
    fields = manifest_fields("tiny", "v1")
    wide = DenoiserConfig.model_validate({**fields["denoiser"], "base_dim": 16})
    write_model_dir(
        tmp_path,
        fields,
        ChunkDenoiser(2, 16, 6, wide),
        InverseDynamics(2, 2, InverseDynamicsConfig(hidden_dim=16, hidden_layers=1)),
        "card",
    )
    with pytest.raises(ModelLoadError, match=r"planner.safetensors: tensor .* has shape"):
        Planner.load(tmp_path)


def test_not_safetensors_is_refused(model_dir):
    path = model_dir / INVDYN_WEIGHTS
    path.write_bytes(b"\x00" * 64)
    manifest = json.loads((model_dir / MANIFEST).read_text())
    manifest["files"][INVDYN_WEIGHTS] = sha256_file(path)
    (model_dir / MANIFEST).write_text(json.dumps(manifest))
    with pytest.raises(ModelLoadError, match=r"invdyn\.safetensors: not a readable safetensors file"):
        Planner.load(model_dir)
