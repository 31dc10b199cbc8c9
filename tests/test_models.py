"""Tests of the DT-Pro models: policy (all token modes), plan encoder/decoder, contrastive loss.

Tiny dimensions so the file runs in seconds on 2 CPU cores.
"""

from __future__ import annotations

import math

import pytest
import torch

from training.method.models.decision_transformer import DecisionTransformer, LastActionPolicy, PolicyConfig
from training.method.models.plan_coder import (
    PlanCoder,
    PlanCoderConfig,
    PlanDecoder,
    PlanEncoder,
    contrastive_plan_loss,
)

OBS, ACT, PLAN, K = 5, 3, 4, 6
MODES = ["fused", "before_state", "separate", "off"]
IMPLS = ["matmul", "sdpa"]
ATOL = 1e-5


def make_dt(mode: str, impl: str = "sdpa", seed: int = 0, **kw) -> DecisionTransformer:
    torch.manual_seed(seed)
    cfg = dict(context_length=K, max_timestep=50, embed_dim=32, n_layers=2, n_heads=4)
    cfg.update(kw)
    return DecisionTransformer(
        PolicyConfig(OBS, ACT, PLAN if mode != "off" else None, plan_token_mode=mode, attn_impl=impl, **cfg)
    ).eval()


def window(b: int = 2, k: int = K, seed: int = 1, t0: int = 3) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {
        "rtg": torch.randn(b, k, 1, generator=g),
        "states": torch.randn(b, k, OBS, generator=g),
        "plans": torch.randn(b, k, PLAN, generator=g),
        "actions": torch.rand(b, k, ACT, generator=g) * 2 - 1,
        "timesteps": (torch.arange(k) + t0).repeat(b, 1),
        "attention_mask": torch.ones(b, k, dtype=torch.long),
    }


def run(model: DecisionTransformer, w: dict[str, torch.Tensor]) -> torch.Tensor:
    with torch.no_grad():
        return model(**w)


# -- policy ----------------------------------------------------------------------------------


@pytest.mark.parametrize("mode", MODES)
def test_shapes_and_bounds(mode: str) -> None:
    model = make_dt(mode)
    w = window(b=3)
    out = run(model, w)
    assert out.shape == (3, K, ACT)
    assert model.predict_last_action(**w).shape == (3, ACT)
    assert out.abs().max() < 1  # tanh head
    assert model.tokens_per_step == (4 if mode in ("separate", "before_state") else 3)
    if mode == "off":  # plans are optional for plain DT and ignored if given
        w_none = {**w, "plans": None}
        torch.testing.assert_close(run(model, w_none), out)
    # Shorter windows than context_length work too (and need no mask).
    short = {key: v[:, :2] for key, v in w.items()}
    short["attention_mask"] = None
    assert run(model, short).shape == (3, 2, ACT)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", MODES)
def test_causality(mode: str, impl: str) -> None:
    """Action at t ignores every input of steps > t and a_t itself; it does see step t's state."""
    model = make_dt(mode, impl)
    w = window()
    base = run(model, w)
    for t in range(K):
        pert = {key: v.clone() for key, v in w.items()}
        for key in ("rtg", "states", "plans", "actions"):
            pert[key][:, t + 1 :] += 10.0
        pert["timesteps"][:, t + 1 :] += 7
        pert["actions"][:, t] = -pert["actions"][:, t]
        out = run(model, pert)
        torch.testing.assert_close(out[:, : t + 1], base[:, : t + 1], atol=1e-6, rtol=0)
        if t + 1 < K:  # not vacuous: later actions do react
            assert not torch.allclose(out[:, t + 1], base[:, t + 1])
    # And step t's own state/plan changes the action at t.
    for key in ("states", "plans") if mode != "off" else ("states",):
        pert = {k_: v.clone() for k_, v in w.items()}
        pert[key][:, 2] += 1.0
        assert not torch.allclose(run(model, pert)[:, 2], base[:, 2])


def test_plan_is_ignored_when_off() -> None:
    model = make_dt("off")
    w = window()
    pert = {**w, "plans": w["plans"] + 100.0}
    torch.testing.assert_close(run(model, pert), run(model, w), atol=0, rtol=0)


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", MODES)
def test_left_padding_equals_short_history(mode: str, impl: str) -> None:
    """A K-window whose first K-k steps are padding (garbage, mask 0) gives, at the real steps,
    the outputs of the model run on just the k real steps; rows with different padding in one
    batch don't interact."""
    model = make_dt(mode, impl)
    real = window(b=2, seed=3)
    ks = [2, 5]  # real steps per row
    padded = {key: v.clone() for key, v in real.items()}
    garbage = {"rtg": float("nan"), "states": 1e30, "plans": float("inf"), "actions": -1e30}
    for row, k in enumerate(ks):
        for key, val in garbage.items():
            padded[key][row, : K - k] = val
        padded["timesteps"][row, : K - k] = 10**6  # out of range: must not matter either
        padded["attention_mask"][row, : K - k] = 0
    out = run(model, padded)
    last = model.predict_last_action(**padded)
    assert torch.isfinite(out).all()
    for row, k in enumerate(ks):
        alone = {key: v[row : row + 1, K - k :] for key, v in real.items()}
        alone["attention_mask"] = None
        ref = run(model, alone)
        torch.testing.assert_close(out[row : row + 1, K - k :], ref, atol=ATOL, rtol=0)
        torch.testing.assert_close(last[row : row + 1], ref[:, -1], atol=ATOL, rtol=0)


def unoptimized_forward(model: DecisionTransformer, w: dict[str, torch.Tensor]) -> torch.Tensor:
    """Reference: every block computes every position, then the read tokens are picked."""
    b, k = w["states"].shape[:2]
    with torch.no_grad():
        x, allowed = model._embed(**w)
        for block in model.blocks:
            x = block(x, allowed)
        x = model.ln_f(x).reshape(b, k, model.tokens_per_step, -1)[:, :, model.action_read_offset]
        return torch.tanh(model.action_head(x))


@pytest.mark.parametrize("impl", IMPLS)
@pytest.mark.parametrize("mode", MODES)
def test_skip_final_layer_matches_full_forward(mode: str, impl: str) -> None:
    """The final layer's skipped positions change nothing: forward (which computes only the read
    positions there) and predict_last_action (only the last one) equal a full computation."""
    model = make_dt(mode, impl, n_layers=3)
    w = window(b=3)
    w["attention_mask"][0, :4] = 0
    w["attention_mask"][1, :1] = 0
    ref = unoptimized_forward(model, w)
    torch.testing.assert_close(run(model, w), ref, atol=1e-6, rtol=0)
    fast = model.predict_last_action(**w, skip_final_layer=True)
    slow = model.predict_last_action(**w, skip_final_layer=False)
    torch.testing.assert_close(fast, ref[:, -1], atol=1e-6, rtol=0)
    torch.testing.assert_close(slow, ref[:, -1], atol=1e-6, rtol=0)


@pytest.mark.parametrize("mode", MODES)
def test_matmul_and_sdpa_agree(mode: str) -> None:
    model = make_dt(mode, "matmul")
    w = window(b=2)
    w["attention_mask"][0, :3] = 0
    a = run(model, w)
    model.set_attn_impl("sdpa")
    torch.testing.assert_close(run(model, w), a, atol=ATOL, rtol=0)


@pytest.mark.parametrize("plan_embed", ["mlp", "linear"])
def test_off_is_dtpro_minus_plan_embedding(plan_embed: str) -> None:
    fused, before, sep, off = (make_dt(m, seed=7, plan_embed=plan_embed).state_dict() for m in MODES)
    extra = {"embed_plan.0.weight", "embed_plan.0.bias", "embed_plan.2.weight", "embed_plan.2.bias"}
    assert set(sep) - set(off) == (extra if plan_embed == "mlp" else {"embed_plan.weight", "embed_plan.bias"})
    assert set(off) <= set(sep) and set(fused) == set(sep) == set(before)
    for key, v in off.items():
        assert sep[key].shape == v.shape
        # Same seed -> same initial shared weights: the DT baseline starts where DT-Pro does.
        torch.testing.assert_close(sep[key], v, atol=0, rtol=0)
        torch.testing.assert_close(fused[key], v, atol=0, rtol=0)


@pytest.mark.parametrize("mode", MODES)
def test_readout_token_holds_the_state(mode: str) -> None:
    """With attention cut (every attention output projection zeroed), a token's output depends on its
    own input only, so the action reveals which token feeds the head. The fused, before_state and
    off layouts read a_t at a token built from S_t; the old "separate" layout read it at the z token,
    so there S_t does not reach the action at all, and z does."""
    model = make_dt(mode, n_layers=1)
    with torch.no_grad():
        for block in model.blocks:
            block.attn.proj.weight.zero_()
            block.attn.proj.bias.zero_()
    w = window(b=1)
    base = run(model, w)[:, -1]
    s2 = dict(w, states=w["states"].clone())
    s2["states"][:, -1] += 3.0
    z2 = dict(w, plans=w["plans"].clone())
    z2["plans"][:, -1] += 3.0
    moved_by_state = not torch.allclose(run(model, s2)[:, -1], base)
    moved_by_plan = not torch.allclose(run(model, z2)[:, -1], base)
    assert model.token_layout[model.action_read_offset] == model.action_read_token
    if mode == "separate":
        assert model.action_read_token == "plan"
        assert not moved_by_state and moved_by_plan
    else:
        assert "state" in model.action_read_token
        assert moved_by_state
        assert moved_by_plan == (mode == "fused")  # before_state: z reaches a_t only through attention


def test_fused_layout_has_three_tokens_per_step() -> None:
    assert make_dt("fused").tokens_per_step == make_dt("off").tokens_per_step == 3
    assert make_dt("before_state").tokens_per_step == make_dt("separate").tokens_per_step == 4


@pytest.mark.parametrize("mode", MODES)
def test_training_step_with_padding_is_finite(mode: str) -> None:
    model = make_dt(mode).train()
    w = window(b=4)
    w["attention_mask"][0, :5] = 0
    w["states"][0, :5] = float("nan")  # padding garbage must not reach the gradients
    opt = model.configure_optimizers(weight_decay=1e-4, lr=1e-3, betas=(0.9, 0.999))
    loss = model.loss(**w)
    loss.backward()
    assert torch.isfinite(loss)
    assert all(torch.isfinite(p.grad).all() for p in model.parameters() if p.grad is not None)
    opt.step()


def test_configure_optimizers_groups() -> None:
    model = make_dt("separate")
    opt = model.configure_optimizers(weight_decay=0.1, lr=1e-4, betas=(0.9, 0.95))
    decay, no_decay = opt.param_groups
    assert decay["weight_decay"] == 0.1 and no_decay["weight_decay"] == 0.0
    names = {id(p): n for n, p in model.named_parameters()}
    decayed = {names[id(p)] for p in decay["params"]}
    assert all(n.endswith(".weight") for n in decayed)
    assert not any("ln" in n or "embed_timestep" in n for n in decayed)
    assert "embed_state.weight" in decayed and "blocks.0.attn.qkv.weight" in decayed
    assert len(decay["params"]) + len(no_decay["params"]) == len(list(model.parameters()))


def test_bad_config_is_rejected() -> None:
    with pytest.raises(ValueError):
        PolicyConfig(OBS, ACT, None, plan_token_mode="separate")
    with pytest.raises(ValueError):
        PolicyConfig(OBS, ACT, PLAN, plan_token_mode="both")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="plan_embed"):
        PolicyConfig(OBS, ACT, PLAN, plan_embed="conv")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="n_heads=3 must divide embed_dim=32"):
        PolicyConfig(OBS, ACT, PLAN, embed_dim=32, n_heads=3)
    with pytest.raises(ValueError):  # window longer than the context the masks were built for
        run(make_dt("off"), window(k=K + 1))


def test_onnx_export_parity(tmp_path) -> None:
    """policy.onnx-style export (dynamic batch); onnxruntime parity on padded windows, batch 3."""
    ort = pytest.importorskip("onnxruntime")
    pytest.importorskip("onnxscript")
    import warnings

    model = make_dt("separate", "sdpa")
    policy = LastActionPolicy(model)
    names = ["rtg", "states", "plans", "actions", "timesteps", "attention_mask"]
    w = window(b=2)
    batch = torch.export.Dim("batch")
    path = tmp_path / "policy.onnx"
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        torch.onnx.export(
            policy,
            tuple(w[n] for n in names),
            path,
            input_names=names,
            output_names=["action"],
            opset_version=18,
            dynamo=True,
            dynamic_shapes={n: {0: batch} for n in names},
        )
    assert not model.training  # export must not flip the model into training mode
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    assert [i.name for i in session.get_inputs()] == names
    for b, pads in [(3, [4, 1, 0]), (1, [0])]:
        x = window(b=b, seed=11)
        for row, p in enumerate(pads):
            x["attention_mask"][row, :p] = 0
            x["states"][row, :p] = 123.0  # padding garbage
        ref = policy(*(x[n] for n in names)).numpy()
        out = session.run(None, {n: x[n].numpy() for n in names})[0]
        assert out.shape == (b, ACT)
        assert abs(out - ref).max() < 1e-4


# -- plan coder ------------------------------------------------------------------------------

N_SUB = 4


def make_decoder(**kw) -> PlanDecoder:
    torch.manual_seed(0)
    cfg = dict(decoder_embed=32, decoder_layers=2, decoder_heads=16)
    cfg.update(kw)
    return PlanDecoder(PlanCoderConfig(OBS, PLAN, N_SUB, **cfg)).eval()


def test_encoder_shapes() -> None:
    enc = PlanEncoder(PlanCoderConfig(OBS, PLAN, N_SUB, encoder_hidden=16, encoder_layers=2))
    assert enc(torch.randn(7, OBS), torch.randn(7, 1)).shape == (7, PLAN)
    assert enc(torch.randn(2, K, OBS), torch.randn(2, K, 1)).shape == (2, K, PLAN)


@pytest.mark.parametrize("n_memory", [1, 3])
@pytest.mark.parametrize("impl", IMPLS)
def test_teacher_decoder_is_causal_over_queries(impl: str, n_memory: int) -> None:
    """Teacher queries: query i sees its own target RTG and all previous subgoals (RTG and state)."""
    dec = make_decoder(attn_impl=impl, n_memory=n_memory, decoder_queries="teacher")
    g = torch.Generator().manual_seed(0)
    z, rtg = torch.randn(2, PLAN, generator=g), torch.randn(2, N_SUB, generator=g)
    states = torch.randn(2, N_SUB, OBS, generator=g)
    with torch.no_grad():
        base = dec(z, rtg, states)
        assert base.shape == (2, N_SUB, OBS)
        for j in range(N_SUB):
            s2 = states.clone()
            s2[:, j] += 5.0  # S^{g_j} is seen by queries > j only
            out = dec(z, rtg, s2)
            torch.testing.assert_close(out[:, : j + 1], base[:, : j + 1], atol=1e-6, rtol=0)
            if j + 1 < N_SUB:
                assert not torch.allclose(out[:, j + 1], base[:, j + 1])
            r2 = rtg.clone()
            r2[:, j] += 5.0  # R̂^{g_j} is seen by queries >= j
            out = dec(z, r2, states)
            torch.testing.assert_close(out[:, :j], base[:, :j], atol=1e-6, rtol=0)
            assert not torch.allclose(out[:, j], base[:, j])
        # Every query reads the plan.
        out = dec(z + 1.0, rtg, states)
        assert not torch.isclose(out, base).all(dim=-1).any()


@pytest.mark.parametrize("impl", IMPLS)
def test_rtg_decoder_reads_every_subgoal_from_z(impl: str) -> None:
    """RTG queries never see a subgoal state: the whole plan must come from z (and the RTGs)."""
    dec = make_decoder(attn_impl=impl, decoder_queries="rtg")
    g = torch.Generator().manual_seed(0)
    z, rtg = torch.randn(2, PLAN, generator=g), torch.randn(2, N_SUB, generator=g)
    states = torch.randn(2, N_SUB, OBS, generator=g)
    with torch.no_grad():
        base = dec(z, rtg, states)
        torch.testing.assert_close(dec(z, rtg, torch.randn_like(states) * 10), base, atol=0, rtol=0)
        torch.testing.assert_close(dec.decode_autoregressive(z, rtg), base, atol=1e-6, rtol=0)
        out = dec(z + 1.0, rtg, states)
        assert not torch.isclose(out, base).all(dim=-1).any()  # every subgoal depends on z
        for j in range(N_SUB):  # R̂^{g_j} is seen by queries >= j (causal self-attention)
            r2 = rtg.clone()
            r2[:, j] += 5.0
            out = dec(z, r2, states)
            torch.testing.assert_close(out[:, :j], base[:, :j], atol=1e-6, rtol=0)


def test_subgoal_decode_errors_show_z_carries_the_plan() -> None:
    """After a little training on a plan that is a function of the state, a shuffled z decodes every
    subgoal worse than the real z with RTG queries."""
    from training.method.models.plan_coder import subgoal_decode_errors

    torch.manual_seed(0)
    coder = PlanCoder(PlanCoderConfig(OBS, PLAN, N_SUB, contrastive_weight=0.0, encoder_hidden=32, decoder_embed=32,
                                      decoder_heads=4, plan_dropout=0.0, decoder_queries="rtg"))
    g = torch.Generator().manual_seed(1)
    s = torch.randn(256, OBS, generator=g)
    batch = {"states_norm": s, "rtg_scaled": torch.zeros(256, 1),
             "subgoal_rtg_scaled": torch.zeros(256, N_SUB),
             "subgoal_states_norm": torch.stack([s * (i + 1) / N_SUB for i in range(N_SUB)], dim=1),
             "next_states_norm": s, "next_rtg_scaled": torch.zeros(256, 1), "traj_ids": torch.arange(256)}
    opt = coder.configure_optimizers(weight_decay=0.0, lr=3e-3)
    for _ in range(150):
        loss = coder.loss(batch)["loss"]
        opt.zero_grad()
        loss.backward()
        opt.step()
    err = subgoal_decode_errors(coder, batch)
    assert set(err) == {"teacher_forced_real", "teacher_forced_shuffled", "from_z_real", "from_z_shuffled"}
    assert len(err["from_z_real"]) == N_SUB
    assert all(r < 0.7 * sh for r, sh in zip(err["from_z_real"], err["from_z_shuffled"]))


def test_decode_autoregressive_is_self_consistent() -> None:
    dec = make_decoder(decoder_queries="teacher")
    z, rtg = torch.randn(3, PLAN), torch.randn(3, N_SUB)
    with torch.no_grad():
        plan = dec.decode_autoregressive(z, rtg)
        # Fed back as teacher-forcing input, the decoder reproduces its own plan.
        torch.testing.assert_close(dec(z, rtg, plan), plan, atol=1e-6, rtol=0)
    assert plan.shape == (3, N_SUB, OBS)


def test_decoder_rejects_bad_heads() -> None:
    with pytest.raises(ValueError, match="decoder_heads=16 must divide decoder_embed=30"):
        PlanCoderConfig(OBS, PLAN, N_SUB, decoder_embed=30, decoder_heads=16)


def test_contrastive_hand_computed() -> None:
    """3 samples, trajectories [0, 0, 1], τ = 0.5, cosine similarities picked by hand."""
    z_t = torch.tensor([[1.0, 0.0], [0.0, 1.0], [1.0, 1.0]])
    z_next = torch.tensor([[2.0, 0.0], [1.0, 0.0], [0.0, 3.0]])  # scale must not matter
    ids = torch.tensor([0, 0, 1])
    # anchor 0: pos cos=1, neg {2}: cos=0          -> -log(e^2 / (e^2 + e^0)) = log(1 + e^-2)
    # anchor 1: pos cos=0, neg {2}: cos=1          -> -log(e^0 / (e^0 + e^2)) = log(1 + e^2)
    # anchor 2: pos cos=1/√2, negs {0, 1}: 1/√2 ×2 -> -log(1/3) = log 3
    expected = (math.log(1 + math.exp(-2)) + math.log(1 + math.exp(2)) + math.log(3)) / 3
    got = contrastive_plan_loss(z_t, z_next, ids, temperature=0.5)
    assert abs(got.item() - expected) < 1e-5


def test_contrastive_aligned_lower_than_shuffled() -> None:
    g = torch.Generator().manual_seed(0)
    b = 32
    z = torch.randn(b, 8, generator=g)
    ids = torch.arange(b)
    aligned = contrastive_plan_loss(z, z + 0.05 * torch.randn(b, 8, generator=g), ids, 0.1)
    shuffled = contrastive_plan_loss(z, z[torch.randperm(b, generator=g)], ids, 0.1)
    assert aligned < shuffled


def test_contrastive_without_negatives_is_finite() -> None:
    z = torch.randn(6, 4, requires_grad=True)
    loss = contrastive_plan_loss(z, torch.randn(6, 4), torch.zeros(6, dtype=torch.long), 0.1)
    loss.backward()
    assert loss.item() == 0.0 and torch.isfinite(z.grad).all()
    # Partly: anchors of a trajectory alone in the batch still count, the others are masked.
    z2 = torch.randn(4, 4)
    mixed = contrastive_plan_loss(z2, z2, torch.tensor([0, 0, 0, 1]), 0.1)
    assert torch.isfinite(mixed) and mixed > 0


def plan_batch(b: int = 32, seed: int = 0) -> dict[str, torch.Tensor]:
    """Synthetic: subgoal states are a fixed function of (state, rtg, subgoal rtg)."""
    g = torch.Generator().manual_seed(seed)
    s = torch.randn(b, OBS, generator=g)
    r = torch.rand(b, 1, generator=g)
    lam = torch.tensor([(N_SUB - i) / N_SUB for i in range(1, N_SUB + 1)])
    sub_r = r * lam  # (b, n)
    sub_s = torch.tanh(s.unsqueeze(1) * sub_r.unsqueeze(-1) + sub_r.unsqueeze(-1))
    return {
        "states_norm": s,
        "rtg_scaled": r,
        "subgoal_rtg_scaled": sub_r,
        "subgoal_states_norm": sub_s,
        "next_states_norm": s + 0.01 * torch.randn(b, OBS, generator=g),
        "next_rtg_scaled": r - 0.01,
        "traj_ids": torch.arange(b) // 4,
    }


def test_plan_coder_loss_decreases() -> None:
    torch.manual_seed(0)
    coder = PlanCoder(PlanCoderConfig(
        OBS,
        PLAN,
        N_SUB,
        contrastive_weight=0.1,
        temperature=0.1,
        encoder_hidden=32,
        decoder_embed=32,
        decoder_heads=4,
        plan_dropout=0.0,
    ))
    opt = coder.configure_optimizers(weight_decay=1e-4, lr=3e-3)
    batch = plan_batch()
    losses = []
    for _ in range(50):
        out = coder.loss(batch)
        opt.zero_grad()
        out["loss"].backward()
        torch.nn.utils.clip_grad_norm_(coder.parameters(), 0.25)
        opt.step()
        losses.append(out["loss"].item())
    assert set(out) == {"loss", "l_pre", "l_reg"}
    assert losses[-1] < 0.5 * losses[0]
    torch.testing.assert_close(out["loss"], out["l_pre"] + 0.1 * out["l_reg"].detach())


def test_plan_coder_eta_zero_turns_regularizer_off() -> None:
    torch.manual_seed(0)
    coder = PlanCoder(PlanCoderConfig(OBS, PLAN, N_SUB, contrastive_weight=0.0, encoder_hidden=16, decoder_embed=16))
    out = coder.loss(plan_batch(b=8))
    torch.testing.assert_close(out["loss"], out["l_pre"])
    assert out["l_reg"] > 0  # still reported
    out["loss"].backward()  # only L_Pre's graph


def test_one_attention_default_and_one_set_of_choices_for_config_and_models() -> None:
    from typing import get_args

    from training.config import TrainConfig
    from training.config_choices import DEFAULT_ATTN_IMPL, PLAN_TOKEN_MODES

    assert TrainConfig().attn_impl == PolicyConfig(OBS, ACT, PLAN).attn_impl == DEFAULT_ATTN_IMPL
    assert PlanCoderConfig(OBS, PLAN, N_SUB).attn_impl == DEFAULT_ATTN_IMPL
    layouts = get_args(TrainConfig.__pydantic_fields__["plan_token_mode"].annotation)
    assert set(layouts) | {"off"} == set(PLAN_TOKEN_MODES)  # the run config's layouts are the policy's, less plain DT


def test_each_model_config_is_a_plain_copy_of_the_run_configs_same_named_fields() -> None:
    """One vocabulary (training/method/models/config_copy.py): the fields each model config shares with
    TrainConfig, by name, and their values copied as they are. A new field on either side that takes
    a name of the other fails here, before it silently copies (say a critic ``n_heads`` the policy's)."""
    from training.config import TrainConfig, build_config
    from training.method.models.return_critic import CriticConfig
    from training.method.trainer import build_plan_coder, build_policy, policy_config

    shared = {
        PolicyConfig: {"plan_dim", "context_length", "max_timestep", "embed_dim", "n_layers", "n_heads", "dropout",
                       "attn_dropout", "resid_dropout", "plan_token_mode", "plan_embed", "attn_impl"},
        PlanCoderConfig: {"plan_dim", "n_subgoals", "contrastive_weight", "temperature", "encoder_hidden",
                          "encoder_layers", "decoder_embed", "decoder_layers", "decoder_heads", "plan_dropout",
                          "decoder_queries", "attn_impl"},
        CriticConfig: {"context_length", "max_timestep", "critic_embed", "critic_layers", "critic_steps",
                       "critic_batch_episodes", "critic_lr"},
    }
    for cls, names in shared.items():
        assert cls.shared_fields(TrainConfig) == names, cls.__name__
    cfg = build_config(dataset="maze2d-umaze-dense", preset="smoke", overrides=[
        "attn_dropout=0.2", "resid_dropout=0.05", "plan_token_mode=before_state", "plan_embed=linear",
        "contrastive_weight=0.3", "decoder_queries=teacher", "plan_dropout=0.2", "critic_embed=48", "critic_lr=1e-3"])
    built = (policy_config(cfg, OBS, ACT), PlanCoderConfig.from_train_config(cfg, obs_dim=OBS),
             CriticConfig.from_train_config(cfg))
    for model_cfg in built:
        assert {n: getattr(model_cfg, n) for n in shared[type(model_cfg)]} == {n: getattr(cfg, n) for n in shared[type(model_cfg)]}
    assert (built[0].obs_dim, built[0].act_dim, built[1].obs_dim) == (OBS, ACT, OBS)
    # plain DT: the one thing the run decides beyond a copy, no plan token
    dt = policy_config(build_config(dataset="maze2d-umaze-dense", preset="smoke", method="dt"), OBS, ACT)
    assert (dt.plan_dim, dt.plan_token_mode) == (None, "off")
    # the configs reach the modules: the coder's and the blocks' rates are the run's
    coder = build_plan_coder(cfg, OBS)
    assert coder.decoder.query_mode == "teacher" and coder.eta == 0.3
    assert {m.p for m in coder.modules() if isinstance(m, torch.nn.Dropout)} == {0.2}
    attn = build_policy(cfg, OBS, ACT).blocks[0].attn
    assert (attn.attn_dropout.p, attn.resid_dropout.p) == (0.2, 0.05)
