"""Checkpoint fingerprints survive new defaulted config fields; a real change is still refused."""

import dataclasses
import hashlib
import json

import pytest
import torch
import torch.nn as nn

from pact_rl.modules.checkpoint import (fingerprint, fingerprint_config, legacy_fingerprint, load_checkpoint,
                                        save_checkpoint)
from pact_rl.modules.flow_model import FlowConfig, FlowTransformer, flow_fingerprint, load_flow, save_flow


@dataclasses.dataclass(frozen=True)
class ToyConfig:
    width: int = 4

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


@dataclasses.dataclass(frozen=True)
class ToyConfigLater:  # ToyConfig after a release added a field with a default
    width: int = 4
    gain: float = 1.0

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


class Toy(nn.Module):
    def __init__(self, config):
        super().__init__()
        self.config = config
        self.lin = nn.Linear(config.width, 2)


def tiny_flow() -> FlowTransformer:
    torch.manual_seed(0)
    return FlowTransformer(FlowConfig.tiny(width=32, depth=1, heads=2, context_dim=8, time_dim=8))


def schema1(config_dict: dict, model: nn.Module) -> str:
    """The fingerprint as it was computed before schema 2 (written out here, not imported)."""
    h = hashlib.sha256(json.dumps(config_dict, sort_keys=True).encode())
    for name, t in sorted(model.state_dict().items()):
        t = t.detach().cpu().contiguous()
        h.update(f"{name}:{t.dtype}:{tuple(t.shape)}".encode())
        h.update(t.view(torch.uint8).numpy().tobytes() if t.numel() else b"")
    return h.hexdigest()[:16]


def test_a_checkpoint_written_before_a_new_defaulted_field_still_loads(tmp_path):
    torch.manual_seed(0)
    save_checkpoint(tmp_path / "toy", Toy(ToyConfig(width=3)), format="toy/1")
    later = load_checkpoint(tmp_path / "toy", lambda cfg: Toy(ToyConfigLater(**cfg)), owner="t", writer="t")
    assert later.config == ToyConfigLater(width=3, gain=1.0)
    # the new field only counts once it leaves its default
    assert fingerprint(Toy(ToyConfigLater(width=3, gain=2.0))) != fingerprint(Toy(ToyConfigLater(width=3)))


def test_fingerprint_hashes_non_default_fields_and_the_schema():
    assert fingerprint_config(ToyConfigLater(width=3)) == {"fingerprint_schema": 2, "width": 3}
    assert fingerprint_config(ToyConfigLater(gain=0.5)) == {"fingerprint_schema": 2, "gain": 0.5}


def test_flow_and_codec_fingerprints_keep_their_schema1_values():
    # policy.json, run records and latent-cache keys hold these values: they must not move
    flow = tiny_flow()
    assert flow_fingerprint(flow) == schema1(flow.config.to_dict(), flow)
    assert fingerprint_config(flow.config) == flow.config.to_dict()
    assert FlowConfig.FINGERPRINT_BASE_FIELDS == {f.name for f in dataclasses.fields(FlowConfig)}


def test_a_schema1_file_whose_config_lacks_a_defaulted_field_still_loads(tmp_path):
    # a file written before mlp_ratio existed: its config has no mlp_ratio and its fingerprint is
    # schema 1's hash of exactly that config
    flow = tiny_flow()
    assert flow.config.mlp_ratio == FlowConfig().mlp_ratio
    _, meta = save_flow(tmp_path / "flow", flow)
    info = json.loads(meta.read_text())
    del info["config"]["mlp_ratio"]
    info["fingerprint"] = schema1(info["config"], flow)
    meta.write_text(json.dumps(info))
    assert info["fingerprint"] == legacy_fingerprint(info["config"], flow) != flow_fingerprint(flow)
    loaded = load_flow(tmp_path / "flow")
    assert loaded.config == flow.config and flow_fingerprint(loaded) == flow_fingerprint(flow)


@pytest.mark.parametrize("field, value, match", [
    ("width", 64, "size mismatch"),  # other shapes: the weights do not fit
    ("heads", 4, "fingerprint mismatch"),  # same shapes, another computation
])
def test_a_real_config_change_is_still_refused(tmp_path, field, value, match):
    _, meta = save_flow(tmp_path / "flow", tiny_flow())
    info = json.loads(meta.read_text())
    info["config"][field] = value
    meta.write_text(json.dumps(info))
    with pytest.raises((ValueError, RuntimeError), match=match):
        load_flow(tmp_path / "flow")
