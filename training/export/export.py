"""`dtpro export`: a trained run → a policy bundle (docs/design.md, "The policy bundle") that serving loads with onnxruntime.

``policy.onnx`` is :class:`LastActionPolicy`: a full left-padded window of K steps with its
attention mask in, the last step's action out, the final layer computing only the position that is
read. The mask makes the first K−1 steps of an episode exact (padding never reaches a real token),
and the batch axis is dynamic so a server can run many episodes in one call.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import io
import json
import logging
import re
import shutil
import warnings
from pathlib import Path
from typing import Any

import numpy as np
import torch

from dtpro_core import context_window
from dtpro_core.bundle import load_bundle, sha256_file
from dtpro_core.manifest import FORMAT_VERSION, Manifest
from training.errors import BundleNameError, UnsupportedExportError
from training.method.models.decision_transformer import LastActionPolicy
from training.method.trainer import RunArtifacts
from training.provenance import git_rev

OPSET = 18
POLICY_INPUTS = list(context_window.POLICY_INPUTS)  # the names every acting path feeds


def export_onnx(module: torch.nn.Module, args: tuple[torch.Tensor, ...], names: list[str], out_names: list[str], path: Path) -> None:
    batch = torch.export.Dim("batch", min=1, max=4096)
    # The exporter narrates every pass ("[torch.onnx] ... ✅") and logs that torchvision's ops are
    # skipped: nothing a user can act on, so both are silenced; a failure still raises.
    quiet = logging.getLogger("torch.onnx")
    level = quiet.level
    quiet.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings(), contextlib.redirect_stdout(io.StringIO()):
            warnings.simplefilter("ignore")
            _onnx_export(module, args, path, names, out_names, batch)
    finally:
        quiet.setLevel(level)


def _onnx_export(module, args, path, names, out_names, batch) -> None:
    torch.onnx.export(
        module,
        args,
        str(path),
        input_names=names,
        output_names=out_names,
        opset_version=OPSET,
        dynamo=True,
        dynamic_shapes={n: {0: batch} for n in names},
        external_data=False,
        verbose=False,
    )


class _Encoder(torch.nn.Module):
    def __init__(self, encoder: torch.nn.Module):
        super().__init__()
        self.encoder = encoder

    def forward(self, states: torch.Tensor, rtg: torch.Tensor) -> torch.Tensor:
        return self.encoder(states, rtg)


class _QueriedEncoder(torch.nn.Module):
    """plan_encoder.onnx of a value-based plan query: V_τ(s, t) and the query folded in before f_θ."""

    def __init__(self, planner: torch.nn.Module):
        super().__init__()
        self.planner = planner

    def forward(self, states: torch.Tensor, rtg: torch.Tensor, timesteps: torch.Tensor) -> torch.Tensor:
        return self.planner(states, rtg, timesteps)


class _Decoder(torch.nn.Module):
    def __init__(self, decoder: torch.nn.Module):
        super().__init__()
        self.decoder = decoder

    def forward(self, z: torch.Tensor, subgoal_rtg: torch.Tensor) -> torch.Tensor:
        return self.decoder.decode_autoregressive(z, subgoal_rtg)


_BUNDLE_NAME = re.compile(r"[A-Za-z0-9._-]+")


def check_bundle_name(name: str) -> None:
    """Refuse a name that is not one folder name: the bundle's folder is ``exported_models/<name>`` and
    the server calls the model by it in URLs (``/v2/models/{name}``), so a ``/`` (a Minari id's) would
    nest folders and split the path. Raises :class:`BundleNameError` naming the safe form."""
    from training.data.names import safe_name

    if not _BUNDLE_NAME.fullmatch(name) or not name.strip("."):
        raise BundleNameError(f"bundle name {name!r}: a bundle name is one folder name (letters, digits, '.', "
                              f"'_', '-'), the model's name in the API; e.g. --name {safe_name(name)}")


def default_bundle_name(run_dir: str | Path) -> str:
    """The name ``dtpro export`` gives a run's bundle without ``--name``: the dataset's folder-safe name
    (training/data/names.py: ``mujoco/hopper/medium-v0`` → ``mujoco-hopper-medium-v0``) for DT-Pro,
    ``<that>-<method>`` for the baselines, as the committed bundles are named (``maze2d-umaze-dense``,
    ``maze2d-umaze-dense-dt``)."""
    from training.config import RunNotFoundError, TrainConfig
    from training.data.names import folder_name

    config = Path(run_dir) / "config.json"
    if not config.is_file():
        raise RunNotFoundError(f"{run_dir} is not a trained run (no config.json); train one with "
                               f"`dtpro train --run-dir {run_dir}`")
    cfg = TrainConfig.load(config)
    return folder_name(cfg.dataset) + ("" if cfg.method == "dtpro" else f"-{cfg.method}")


def _spec(name: str, shape: list[int | str], dtype: str) -> dict[str, Any]:
    return {"name": name, "shape": shape, "dtype": dtype}


def export_bundle(
    art: RunArtifacts,
    out_dir: str | Path,
    name: str,
    evaluation: dict[str, Any],
    max_episode_steps: int,
    action_low: np.ndarray,
    action_high: np.ndarray,
    include_decoder: bool = False,
    skip_final_layer: bool = True,
) -> Path:
    """Write ``out_dir`` (replacing it) with the ONNX files and a manifest, then verify it loads."""
    from training.method.evaluate import eval_env_of

    check_bundle_name(name)
    cfg, policy = art.cfg, art.policy.eval()
    if cfg.rtg_tokens == "critic":
        raise UnsupportedExportError(
            f"{art.run_dir}: rtg_tokens='critic' runs count R̂ down by their critic's reward estimate at run "
            "time, and a bundle carries no critic yet (no critic.onnx, no per-episode critic tile in the "
            "server's store): evaluate it with `dtpro eval`; docs/decisions.md, 'Algorithm 2 in full'")
    eval_env = eval_env_of(art.dataset, cfg)
    out = Path(out_dir)
    tmp = out.with_name(out.name + ".partial")
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir(parents=True)
    k, obs_dim, act_dim = cfg.context_length, art.dataset.obs_dim, art.dataset.act_dim
    plan_dim = int(policy.plan_dim or 0)
    p_in = max(plan_dim, 1)  # DT bundles keep the plans input (width 1, ignored) so all share one signature

    b = 2
    window = (
        torch.zeros(b, k, 1),
        torch.zeros(b, k, obs_dim),
        torch.zeros(b, k, p_in),
        torch.zeros(b, k, act_dim),
        torch.zeros(b, k, dtype=torch.int64),
        torch.ones(b, k),
    )
    # Attention written out (matmul + masked_fill + softmax) runs 3-10% faster in onnxruntime than
    # torch's SDPA decomposition (which adds a mask Where + Add and an IsNaN guard per layer), at
    # the same parity; same weights, so only the graph changes (docs/onnx.md, tests/test_quantize.py).
    attn_impl = policy.blocks[0].attn.attn_impl
    policy.set_attn_impl("matmul")
    try:
        export_onnx(LastActionPolicy(policy, skip_final_layer), window, POLICY_INPUTS, ["action"], tmp / "policy.onnx")
    finally:
        policy.set_attn_impl(attn_impl)  # the caller's model is left as it was given
    files: dict[str, Any] = {
        "policy": {
            "file": "policy.onnx",
            "inputs": [
                _spec("rtg", ["batch", k, 1], "float32"),
                _spec("states", ["batch", k, obs_dim], "float32"),
                _spec("plans", ["batch", k, p_in], "float32"),
                _spec("actions", ["batch", k, act_dim], "float32"),
                _spec("timesteps", ["batch", k], "int64"),
                _spec("attention_mask", ["batch", k], "float32"),
            ],
            "outputs": [_spec("action", ["batch", act_dim], "float32")],
        }
    }
    if art.coder is not None:
        enc_inputs = [_spec("states", ["batch", obs_dim], "float32"), _spec("rtg", ["batch", 1], "float32")]
        if cfg.plan_query == "paper":  # the graph every bundle before the plan query had
            enc = _Encoder(art.coder.encoder.eval())
            export_onnx(enc, (torch.zeros(b, obs_dim), torch.zeros(b, 1)), ["states", "rtg"], ["plan"], tmp / "plan_encoder.onnx")
        else:
            enc = _QueriedEncoder(art.planner())
            export_onnx(enc, (torch.zeros(b, obs_dim), torch.zeros(b, 1), torch.zeros(b, dtype=torch.int64)),
                        ["states", "rtg", "timesteps"], ["plan"], tmp / "plan_encoder.onnx")
            enc_inputs.append(_spec("timesteps", ["batch"], "int64"))
        files["plan_encoder"] = {
            "file": "plan_encoder.onnx",
            "inputs": enc_inputs,
            "outputs": [_spec("plan", ["batch", plan_dim], "float32")],
        }
        if include_decoder:
            n = cfg.n_subgoals
            dec = _Decoder(art.coder.decoder.eval())
            export_onnx(dec, (torch.zeros(b, plan_dim), torch.zeros(b, n)), ["z", "subgoal_rtg"], ["subgoal_states"], tmp / "plan_decoder.onnx")
            files["plan_decoder"] = {
                "file": "plan_decoder.onnx",
                "inputs": [_spec("z", ["batch", plan_dim], "float32"), _spec("subgoal_rtg", ["batch", n], "float32")],
                "outputs": [_spec("subgoal_states", ["batch", n, obs_dim], "float32")],
            }
    for spec in files.values():
        spec["sha256"] = sha256_file(tmp / spec["file"])
        spec["opset"] = OPSET

    layout = list(policy.token_layout)
    from importlib.metadata import PackageNotFoundError, version

    try:
        dtpro_version = version("dtpro")
    except PackageNotFoundError:
        dtpro_version = "0+unknown"
    manifest = {
        "format_version": FORMAT_VERSION,
        "name": name,
        "version": cfg.hash(),
        "method": cfg.method,
        # the env and frame the policy was trained for (from the data: training/data/env_resolution.py)
        "env_id": eval_env.base_env_id,
        "env_frame": eval_env.frame,
        "dataset_id": eval_env.data_name,
        "obs_dim": obs_dim,
        # dict data read with --obs-keys: the keys and widths of the flat observation (absent: it is flat)
        **({"observation_layout": eval_env.layout.to_json()} if eval_env.layout is not None else {}),
        "act_dim": act_dim,
        "plan_dim": plan_dim,
        "context_length": k,
        "tokens_per_step": policy.tokens_per_step,
        "token_layout": layout,
        "action_read_token": layout[policy.action_read_offset],
        "max_timestep": cfg.max_timestep,
        "max_episode_steps": int(max_episode_steps),
        **{k2: v for k2, v in art.normalizer.to_dict().items()},
        # z standardization, applied by the server to the encoder's output (absent: identity)
        **(art.plan_stats.to_dict() if art.plan_stats is not None and plan_dim else {}),
        **({"plan_query": cfg.plan_query} if cfg.plan_query != "paper" else {}),  # absent = the paper's (older bundles)
        "action_low": [float(x) for x in action_low],
        "action_high": [float(x) for x in action_high],
        "default_target_return": float(art.target_return),
        **files,
        "training_config_hash": cfg.hash(),
        "training_config": cfg.to_dict(),
        "evaluation": evaluation,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "dtpro_version": dtpro_version,
        "git_rev": git_rev(),
    }
    Manifest.model_validate(manifest)  # fail here, not in the server, if export wrote nonsense
    (tmp / "manifest.json").write_text(json.dumps(manifest, indent=2) + "\n")
    load_bundle(tmp)  # hashes, names and shapes check out
    shutil.rmtree(out, ignore_errors=True)
    tmp.replace(out)
    return out


def export_and_evaluate(
    run_dir: str | Path,
    out_dir: str | Path,
    name: str,
    eval_episodes: int = 100,
    include_decoder: bool = False,
    command: str = "",
) -> dict[str, Any]:
    """Export a run, then score the *bundle* (onnxruntime) and record that in its manifest."""
    from dtpro_core.envs.registry import make_eval_env, max_episode_steps
    from training.method.evaluate import env_id_of, evaluate_actor, reference_scores, suite_reference
    from training.method.trainer import load_run

    art = load_run(run_dir)
    env_id = env_id_of(art.dataset, art.cfg)
    env = make_eval_env(env_id)
    low, high = env.action_space.low, env.action_space.high
    env.close()
    out = export_bundle(
        art, out_dir, name, {"status": "pending"}, max_episode_steps(env_id), low, high, include_decoder
    )
    bundle = load_bundle(out)
    ev, _ = evaluate_actor(
        bundle, bundle.normalizer, env_id, eval_episodes, art.cfg.eval_seed, art.target_return, reference_scores(art.dataset, art.cfg),
        progress_label="export: scoring the bundle (onnxruntime)", suite=suite_reference(art.dataset, art.cfg),
    )
    ev.pop("returns", None)
    ev["seeds"] = f"{ev['seeds'][0]}..{ev['seeds'][-1]}"  # eval_seed + i, i < n_episodes
    ev["runtime"] = "onnxruntime"
    ev["command"] = command
    ev["train_command"] = art.cfg.extra.get("command", "")
    mpath = out / "manifest.json"
    manifest = json.loads(mpath.read_text())
    manifest["evaluation"] = ev
    Manifest.model_validate(manifest)
    mpath.write_text(json.dumps(manifest, indent=2) + "\n")
    return manifest
