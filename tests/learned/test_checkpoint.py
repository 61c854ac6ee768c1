"""Checkpoint round trip, config-mismatch refusal, integrity and weights_only loading."""

import json

import numpy as np
import pytest
import torch

from packbench.config import to_dict
from packbench.learned.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    checkpoint_paths,
    load_checkpoint,
    read_checkpoint_meta,
    save_checkpoint,
)
from packbench.learned.networks import CandidateQNet, NetConfig
from packbench.learned.rainbow import Learner

NET = NetConfig(cnn_channels=(4, 4, 4), point_channels=(8, 16), state_dim=16, cand_dim=8,
                head_hidden=16, atoms=5)
CONFIG = {"container": [0.32, 0.32, 0.3], "dh": 0.01, "dtheta": [0.0, 1.5707963267948966],
          "n_candidates": 500, "n_points": 1024, "dataset": {"name": "blockout", "schema": 1},
          "net": to_dict(NET)}




def _obs():
    g = torch.Generator().manual_seed(0)
    mask = torch.ones(2, 7, dtype=torch.bool)
    return (torch.rand(2, 6, 6, generator=g), torch.rand(2, 20, 3, generator=g) * 0.1,
            torch.rand(2, 7, 4, generator=g) * 0.3, mask)


def test_save_checkpoint__learner_round_trip(tmp_path):
    learner = Learner(NET)
    learner.updates = 17
    pt, js = save_checkpoint(tmp_path / "run" / "ckpt", learner, CONFIG, extra={"env_steps": 1234})
    assert pt.name == "ckpt.pt" and js.name == "ckpt.json"
    state, config = load_checkpoint(tmp_path / "run" / "ckpt", expected_config=CONFIG)
    assert config == json.loads(json.dumps(CONFIG))
    other = Learner(NetConfig.from_dict({**to_dict(NET), "seed": 9}))
    other.load_state_dict(state)
    assert other.updates == 17
    learner.online.eval(), other.online.eval()
    torch.testing.assert_close(learner.online(*_obs())[1], other.online(*_obs())[1])
    meta = read_checkpoint_meta(js)
    assert meta["counters"] == {"updates": 17} and meta["extra"] == {"env_steps": 1234}
    assert meta["kind"] == "learner" and meta["packbench_version"]
    # The .pt file is plain tensors/numbers: torch's safe loader reads it on its own.
    assert "optimizer" in torch.load(pt, weights_only=True)


def test_save_checkpoint__module_round_trip_and_suffix_handling(tmp_path):
    net = CandidateQNet(NET)
    save_checkpoint(tmp_path / "policy.pt", net, CONFIG)
    assert checkpoint_paths(tmp_path / "policy.json") == (tmp_path / "policy.pt", tmp_path / "policy.json")
    state, config = load_checkpoint(tmp_path / "policy", CONFIG)
    fresh = CandidateQNet(NetConfig.from_dict({**config["net"], "seed": 3}))
    assert NetConfig.from_dict(config["net"]) == NET
    fresh.load_state_dict(state)
    assert all(torch.equal(a, b) for a, b in zip(net.state_dict().values(), fresh.state_dict().values()))
    assert read_checkpoint_meta(tmp_path / "policy")["kind"] == "module"


def test_load_checkpoint__refuses_a_mismatched_config_naming_each_key(tmp_path):
    save_checkpoint(tmp_path / "c", CandidateQNet(NET), CONFIG)
    expected = {**CONFIG, "dh": 0.02, "dataset": {"name": "blockout", "schema": 2}, "n_points": 1024}
    with pytest.raises(CheckpointMismatchError) as err:
        load_checkpoint(tmp_path / "c", expected)
    msg = str(err.value)
    assert "dh: saved 0.01, expected 0.02" in msg
    assert "dataset.schema: saved 1, expected 2" in msg
    assert "n_points" not in msg and "2 key(s)" in msg
    with pytest.raises(CheckpointMismatchError, match=r"reward_scale: saved '<missing>', expected 10"):
        load_checkpoint(tmp_path / "c", {"reward_scale": 10})
    # Tuples vs lists and int vs float of the same value are not differences.
    load_checkpoint(tmp_path / "c", {"container": (0.32, 0.32, 0.30), "n_candidates": 500.0})


def test_load_checkpoint__refuses_torn_or_missing_files(tmp_path):
    pt, js = save_checkpoint(tmp_path / "c", CandidateQNet(NET), CONFIG)
    data = bytearray(pt.read_bytes())
    data[-20] ^= 0xFF
    pt.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256"):
        load_checkpoint(tmp_path / "c")
    with pytest.raises(CheckpointError, match="metadata not found"):
        load_checkpoint(tmp_path / "nothing")
    js.write_text(json.dumps({"format": "something-else"}))
    with pytest.raises(CheckpointError, match="not a packbench-checkpoint"):
        load_checkpoint(tmp_path / "c")


def test_load_checkpoint__a_corrupt_pt_with_a_matching_hash_is_one_clear_error(tmp_path):
    import hashlib

    pt, js = save_checkpoint(tmp_path / "c", CandidateQNet(NET), CONFIG)
    pt.write_bytes(b"garbage, not a zip archive")
    meta = json.loads(js.read_text())
    meta["weights_sha256"] = hashlib.sha256(pt.read_bytes()).hexdigest()
    js.write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="not a readable torch checkpoint") as info:
        load_checkpoint(tmp_path / "c")
    assert "weights_only=False" not in str(info.value) and str(pt) in str(info.value)


def test_save_checkpoint__refuses_non_tensor_state(tmp_path):
    class Bad:
        def state_dict(self):
            return {"w": torch.zeros(2), "obj": np.zeros(3)}

    with pytest.raises(CheckpointError, match="obj: ndarray"):
        save_checkpoint(tmp_path / "bad", Bad(), CONFIG)
    assert not list(tmp_path.iterdir())
