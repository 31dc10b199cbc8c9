"""The device path: batches gathered on a device equal the NumPy ones, a run with the device named
equals the default bit for bit, bf16 "auto" resolves into the hash, and bad device names are refused."""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest
import torch

from dtpro_core.features import Normalizer
from training.config import ConfigError, build_config, resolve_numerics
from training.data.loading import load_dataset
from training.device import native_bf16, resolve_device
from training.method.plan_search import build_subgoal_dataset
from training.method.sequence_data import DeviceBatches, PreparedData, sample_plan_batch, sample_policy_batch
from training.method.trainer import train

DATASET = "maze2d-umaze-dense"


@pytest.fixture(scope="module")
def prepared(tiny_dataset_dir):
    ds = load_dataset(DATASET, tiny_dataset_dir)
    st = ds.stats()
    norm = Normalizer(st.state_mean, st.state_std, 100.0)
    data = PreparedData.build(ds, norm, ds.returns_to_go(), 1000)
    subgoals = build_subgoal_dataset(ds, 5, seed=0)
    plans = np.random.default_rng(0).normal(size=(data.n_steps, 4)).astype(np.float32)
    return data, norm, subgoals, plans


@pytest.mark.parametrize("drop", [0.0, 0.3])
def test_device_batches_equal_the_numpy_batches_bit_for_bit(prepared, drop):
    data, norm, subgoals, plans = prepared
    dev = DeviceBatches(data, torch.device("cpu"), plans=plans, subgoals=subgoals, norm=norm)
    r_np, r_dev = np.random.default_rng(7), np.random.default_rng(7)
    for _ in range(3):  # several draws: the generators must stay in step too
        want = sample_policy_batch(data, plans, 32, 20, r_np, drop)
        got = dev.policy(32, 20, r_dev, drop)
        assert sorted(want) == sorted(got)
        for k in want:
            assert got[k].dtype == torch.from_numpy(want[k]).dtype, k
            np.testing.assert_array_equal(got[k].numpy(), want[k], err_msg=k)
        want_p = sample_plan_batch(data, subgoals, norm, 64, r_np)
        got_p = dev.plan(64, r_dev)
        for k in want_p:
            np.testing.assert_array_equal(got_p[k].numpy(), want_p[k], err_msg=k)


def _weights(run_dir):
    out = {}
    for stage in ("stage1", "stage2"):
        ck = torch.load(run_dir / f"{stage}.pt", weights_only=False)
        out.update({f"{stage}.{k}": v for k, v in ck["model"].items()})
    return out


def test_naming_the_device_trains_the_same_model_as_the_default(tiny_dataset_dir, tmp_path):
    runs = {}
    for name, device in (("auto", None), ("cpu", "cpu")):
        kw = {"device": device} if device else {}
        cfg = build_config(dataset=DATASET, preset="smoke", data_dir=str(tiny_dataset_dir),
                           run_dir=str(tmp_path / name), overrides=["stage2_steps=12", "stage1_steps=8"], **kw)
        art = train(cfg, quiet=True)
        runs[name] = (art, _weights(tmp_path / name))
    (a, wa), (b, wb) = runs["auto"], runs["cpu"]
    assert a.cfg.hash() == b.cfg.hash()
    assert a.losses == b.losses
    assert wa.keys() == wb.keys()
    for k in wa:
        assert torch.equal(wa[k], wb[k]), k


def test_bf16_auto_resolves_to_this_machine_and_hashes_as_the_explicit_value():
    auto = build_config(dataset=DATASET, preset="cpu")
    assert auto.bf16 == "auto"
    resolved = resolve_numerics(auto)
    assert resolved.bf16 is native_bf16("cpu")
    explicit = build_config(dataset=DATASET, preset="cpu", overrides=[f"bf16={str(native_bf16('cpu')).lower()}"])
    other = build_config(dataset=DATASET, preset="cpu", overrides=[f"bf16={str(not native_bf16('cpu')).lower()}"])
    assert auto.hash() == resolved.hash() == explicit.hash() != other.hash()
    assert build_config(dataset=DATASET, overrides=["bf16=auto"]).bf16 == "auto"
    with pytest.raises(ConfigError, match="bf16"):
        build_config(dataset=DATASET, overrides=["bf16=maybe"])


def test_device_and_compile_are_not_part_of_the_hash():
    base = build_config(dataset=DATASET, preset="cpu", overrides=["bf16=false"])
    for sets in (["device=cpu"], ["device=cuda:3"], ["compile=true"]):
        assert build_config(dataset=DATASET, preset="cpu", overrides=["bf16=false", *sets]).hash() == base.hash()


def test_a_device_torch_cannot_use_is_refused_with_the_reason():
    assert resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ConfigError, match="not a torch device"):
        resolve_device("gpu0")
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="sees no CUDA GPU"):
            resolve_device("cuda")


def _dtpro(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dtpro_cli", *args], capture_output=True, text=True, timeout=120)


def test_a_config_file_is_not_overridden_by_flags_the_user_did_not_give(tmp_path):
    f = tmp_path / "c.json"
    f.write_text(json.dumps({"method": "dt", "seed": 3, "dataset": "maze2d-medium-dense"}))
    out = _dtpro("train", "--config", str(f), "--print-config")
    assert out.returncode == 0, out.stderr
    cfg = json.loads(out.stdout)
    assert (cfg["method"], cfg["seed"], cfg["dataset"]) == ("dt", 3, "maze2d-medium-dense")
    # the dataset's own file applies to a dataset named only in the config file (medium: max_timestep 600)
    assert cfg["max_timestep"] == build_config(dataset="maze2d-medium-dense").max_timestep
    assert cfg["bf16"] is native_bf16("cpu")  # printed resolved: what the run will train in
    # flags the user gives still win over the file
    cfg = json.loads(_dtpro("train", "--config", str(f), "--seed", "5", "--method", "dtpro", "--print-config").stdout)
    assert (cfg["method"], cfg["seed"]) == ("dtpro", 5)


def test_train_refuses_a_device_it_cannot_use_in_one_line():
    out = _dtpro("train", "--device", "cuda:7" if torch.cuda.is_available() else "cuda", "--print-config")
    assert out.returncode != 0
    assert "device=" in out.stderr and "Traceback" not in out.stderr
