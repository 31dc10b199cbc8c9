"""The ablation switches do what they claim, and the ablation tables/figures come from the ledger."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest

from training.config import build_config
from training.data.loading import load_dataset
from training.lab import ledger, results
from training.lab.ablations import collect, render_ablations
from training.lab.pipeline import train_and_record
from training.method.plan_search import build_subgoal_dataset
from training.method.subgoal_noise import add_subgoal_noise

DATASET = "maze2d-umaze-dense"


@pytest.fixture(scope="module")
def tiny(tiny_dataset_dir):
    return load_dataset(DATASET, tiny_dataset_dir)


def test_random_and_fixed_subgoals_differ_from_plan_search_on_a_known_episode(tiny):
    start, end = (int(x[0]) for x in tiny.episode_bounds())
    picks = {m: build_subgoal_dataset(tiny, 5, method=m, seed=0).subgoal_index[start:end] for m in ("rtg", "random", "fixed")}
    for m, idx in picks.items():  # every method: n future subgoals inside the episode, in time order
        assert idx.shape == (end - start, 5)
        assert (idx >= np.arange(start, end)[:, None]).all() and (idx < end).all()
        assert (np.diff(idx, axis=1) >= 0).all(), m
    assert not np.array_equal(picks["random"], picks["rtg"])
    assert not np.array_equal(picks["fixed"], picks["rtg"])
    # fixed interval: from the first step, subgoals ceil(T / n) steps apart
    step = -(-(end - start) // 5)
    np.testing.assert_array_equal(picks["fixed"][0] - start, np.minimum(np.arange(1, 6) * step, end - start - 1))


def test_subgoal_noise_corrupts_that_share_with_the_documented_scale(tiny):
    sub = build_subgoal_dataset(tiny, 5)
    std = tiny.stats().state_std
    same, mask0 = add_subgoal_noise(sub, 0.0, 1.0, std, seed=0)
    np.testing.assert_array_equal(same.subgoal_states, sub.subgoal_states)
    assert not mask0.any()
    for share in (0.2, 0.6):
        noisy, mask = add_subgoal_noise(sub, share, 0.5, std, seed=3)
        changed = (noisy.subgoal_states != sub.subgoal_states).any(axis=-1)
        np.testing.assert_array_equal(changed, mask)
        assert abs(changed.mean() - share) < 0.03
        # untouched labels are bit-identical; indices and RTGs are never touched
        np.testing.assert_array_equal(noisy.subgoal_states[~mask], sub.subgoal_states[~mask])
        np.testing.assert_array_equal(noisy.subgoal_index, sub.subgoal_index)
        np.testing.assert_array_equal(noisy.subgoal_rtg, sub.subgoal_rtg)
        # N(0, (0.5 * state std)^2) per dimension
        z = (noisy.subgoal_states[mask] - sub.subgoal_states[mask]) / std
        np.testing.assert_allclose(z.std(axis=0), 0.5, rtol=0.1)
    a, _ = add_subgoal_noise(sub, 0.4, 1.0, std, seed=1)
    b, _ = add_subgoal_noise(sub, 0.4, 1.0, std, seed=1)
    np.testing.assert_array_equal(a.subgoal_states, b.subgoal_states)  # deterministic per seed
    with pytest.raises(ValueError, match="share"):
        add_subgoal_noise(sub, 1.5, 1.0, std, seed=0)


def test_noisy_subgoal_run_records_its_noise_and_is_its_own_variant(tiny_dataset_dir, tmp_path):
    cfg = build_config(dataset=DATASET, preset="smoke", data_dir=str(tiny_dataset_dir), run_dir=str(tmp_path / "n"),
                       eval_episodes=1, overrides=["subgoal_noise_share=0.4"])
    res = train_and_record(cfg, ledger_path=tmp_path / "l.jsonl", quiet=True)
    assert abs(res["diagnostics"]["subgoal_noise"]["corrupted_share"] - 0.4) < 0.05
    clean = build_config(dataset=DATASET, preset="smoke", data_dir=str(tiny_dataset_dir))
    assert res["variant"] != clean.hash(include_seed=False)
    with pytest.raises(ValueError, match="subgoal_noise_share"):
        build_config(dataset=DATASET, overrides=["subgoal_noise_share=2"])


def _row(method: str, seed: int, score: float, **changes) -> dict:
    cfg = build_config(dataset=DATASET, preset="cpu", method=method, seed=seed, num_threads=1,
                       overrides=[f"{k}={v}" for k, v in changes.items()])
    if cfg.bf16 == "auto":  # a recorded row holds the bool its run resolved, never "auto"
        cfg = dataclasses.replace(cfg, bf16=True)
    row = {"dataset": DATASET, "method": method, "seed": seed, "normalized_score": score, "return_mean": score,
           "train_steps": {"stage1": cfg.stage1_steps, "stage2": cfg.stage2_steps}, "wall_s": {"stage2_s": 1.0},
           "variant": cfg.hash(include_seed=False), "config": cfg.to_dict()}
    if method == "dtpro":
        row |= {"normalized_score_zeroed_z": score / 2, "normalized_score_shuffled_z": score / 4}
    return row


def test_ablation_tables_and_figures_render_from_a_fixture_ledger(tmp_path, capsys):
    from dtpro_cli.main import main as cli_main

    led = tmp_path / "ledger.jsonl"
    rows = [_row("dt", 0, 30.0), _row("dt", 1, 32.0), _row("dtpro", 0, 40.0), _row("dtpro", 1, 44.0),
            _row("dtpro", 0, 20.0, subgoal_method="random"), _row("dtpro", 1, 24.0, subgoal_method="random"),
            _row("dtpro", 0, 38.0, subgoal_noise_share=0.2), _row("dtpro", 1, 36.0, subgoal_noise_share=0.2),
            _row("dtpro", 0, 10.0, n_subgoals=3),
            # a row with two changes belongs to no study; a longer budget is not the reference
            _row("dtpro", 0, 99.0, n_subgoals=3, contrastive_weight=0.0), _row("dtpro", 0, 98.0, stage2_steps=16000),
            _row("dt", 0, 97.0, stage2_steps=16000)]
    for r in rows:
        ledger.append(r, led, rev="abc1234")
    studies = {s.study.key: s for s in collect(ledger.load(led), DATASET)}
    assert [r["normalized_score"] for r in studies["n_subgoals"].settings[3]] == [10.0]
    assert len(studies["contrastive_weight"].settings) == 1  # only the default: the double change is out
    assert [r["normalized_score"] for r in studies["subgoal_method"].dt_rows] == [30.0, 32.0]
    text = render_ablations(ledger.load(led), [DATASET])
    assert "| random | DT-Pro | 2 | 22.0 ± 2.8 | s0 20.0, s1 24.0 | 11.0 ± 1.4 | 5.5 ± 0.7 | 2/2 | abc1234 |" in text
    assert "| RTG decay (plan search) (default) | DT-Pro | 2 | 42.0 ± 2.8 |" in text
    assert "| — | DT (reference) | 2 | 31.0 ± 1.4 |" in text
    assert "| 20% | DT-Pro | 2 | 37.0 ± 1.4 |" in text and "99.0" not in text and "98.0" not in text
    # a study with nothing but its default is not a table, it is named as not run yet
    assert "Contrastive regularizer (§5.3.2)" not in text.split("Not run yet")[0]
    assert f"Not run yet on {DATASET} (only the references): Contrastive regularizer" in text
    doc, figs = tmp_path / "results.md", tmp_path / "figs"
    assert cli_main(["results", "--ablations", "--ledger", str(led), "--datasets", DATASET,
                     "--doc", str(doc), "--figures", str(figs)]) == 0
    # the study tables are part of the one results doc, with their figures
    assert "## Ablation and robustness studies" in doc.read_text() and "22.0 ± 2.8" in doc.read_text()
    assert "22.0 ± 2.8" in capsys.readouterr().out
    assert f"![{DATASET}-n_subgoals](figs/{DATASET}-n_subgoals.png)" in doc.read_text()
    pngs = sorted(p.name for p in figs.glob("*.png"))
    # the 16,000-step rows are in no study table, but they are the second point of the budget figure
    assert pngs == [f"budget-{DATASET}.png", f"{DATASET}-n_subgoals.png", f"{DATASET}-subgoal_noise_share.png"]
    assert all((figs / p).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_a_seed_rerun_at_a_clean_commit_replaces_the_dirty_row_in_tables(tmp_path):
    led = tmp_path / "ledger.jsonl"
    ledger.append(_row("dt", 0, 30.0), led, rev="aaa1111")
    ledger.append(_row("dt", 1, 90.0), led, rev="bbb2222-dirty")
    ledger.append(_row("dt", 1, 34.0), led, rev="ccc3333")
    ledger.append(_row("dt", 1, 80.0), led, rev="ddd4444-dirty")  # a later dirty row does not win
    table = results.render_table(ledger.load(led))
    assert "| 2 | 32.0 ± 2.8 |" in table and "aaa1111, ccc3333" in table
    assert len(ledger.load(led)) == 4  # nothing is deleted from the ledger


def test_dirty_rows_are_in_no_generated_table_and_the_doc_counts_them(tmp_path):
    from training.lab.results import render_doc

    led = tmp_path / "ledger.jsonl"
    rows = [_row("dt", 0, 30.0), _row("dt", 1, 32.0), _row("dtpro", 0, 40.0), _row("dtpro", 1, 44.0),
            _row("dtpro", 0, 20.0, subgoal_method="random"), _row("dtpro", 1, 24.0, subgoal_method="random")]
    for r in rows:
        ledger.append(r, led, rev="abc1234")
    ledger.append(_row("dtpro", 2, 91.0, subgoal_method="random"), led, rev="bbb2222-dirty")  # a third seed, dirty
    ledger.append(_row("dt", 2, 93.0), led, rev="bbb2222-dirty")
    doc = render_doc(ledger.load(led), [DATASET])
    assert "91.0" not in doc and "93.0" not in doc
    assert "| random | DT-Pro | 2 | 22.0 ± 2.8 |" in doc and "| — | DT (reference) | 2 | 31.0 ± 1.4 |" in doc
    assert "2 of 8) are left out of every table here" in doc


def test_rows_recorded_before_newer_keys_existed_keep_their_study(tmp_path):
    # keys added later (device, compile, attn/resid dropout) are absent from old rows: they mean what
    # the keys' neutral values mean, so the row stays in its study and the reference stays the reference
    old = [_row("dt", 0, 30.0), _row("dtpro", 0, 40.0), _row("dtpro", 0, 20.0, subgoal_method="random")]
    for r in old:
        for k in ("device", "compile", "attn_dropout", "resid_dropout"):
            r["config"].pop(k, None)
    studies = {s.study.key: s for s in collect(old, DATASET)}
    assert [r["normalized_score"] for r in studies["subgoal_method"].settings["random"]] == [20.0]
    assert [r["normalized_score"] for r in studies["subgoal_method"].settings["rtg"]] == [40.0]
    assert [r["normalized_score"] for r in studies["subgoal_method"].dt_rows] == [30.0]


def test_fp32_rows_form_their_own_study_tables_with_their_own_references(tmp_path):
    # a machine without native bf16 trains the study with bf16=false: those rows compare with fp32
    # references only, under their own heading, and never average with the preset's bf16 rows
    led = tmp_path / "ledger.jsonl"
    rows = [_row("dt", 0, 30.0), _row("dtpro", 0, 40.0), _row("dtpro", 0, 20.0, subgoal_method="random"),
            _row("dt", 0, 50.0, bf16="false"), _row("dt", 1, 52.0, bf16="false"),
            _row("dtpro", 0, 60.0, bf16="false"), _row("dtpro", 1, 62.0, bf16="false"),
            _row("dtpro", 0, 70.0, bf16="false", subgoal_method="fixed"), _row("dtpro", 1, 74.0, bf16="false", subgoal_method="fixed")]
    rows[-1]["normalized_score_zeroed_z"] = 80.0  # this seed fails the z check: z = 0 does better than its own z
    for r in rows:
        ledger.append(r, led, rev="abc1234")
    text = render_ablations(ledger.load(led), [DATASET])
    own, fp32 = text.split(f"### {DATASET}, fp32: Subgoal selection")
    own = own.split(f"### {DATASET}: Subgoal selection")[1].split("###")[0]
    assert "| — | DT (reference) | 1 | 30.0 |" in own and "| random | DT-Pro | 1 | 20.0 |" in own and "| fixed interval |" not in own
    fp32 = fp32.split("###")[0]
    assert "| — | DT (reference) | 2 | 51.0 ± 1.4 |" in fp32
    assert "| RTG decay (plan search) (default) | DT-Pro | 2 | 61.0 ± 1.4 |" in fp32
    assert "| fixed interval | DT-Pro | 2 | 72.0 ± 2.8 | s0 70.0, s1 74.0 | 57.5 ± 31.8 | 18.0 ± 0.7 | 1/2 |" in fp32
    assert "| random |" not in fp32
    # the fp32 study point is an ablation row (left out of the README's main table), its reference is not
    table = results.render_table(ledger.load(led))
    assert "70.0" not in table and "61.0 ± 1.4" in table and "fp32" in table
