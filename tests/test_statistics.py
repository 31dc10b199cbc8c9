"""The results statistics (training/lab/statistics.py) on hand-checkable inputs, and the tables and figure
that `dtpro results` generates from them (training/lab/results.py): default variant only, clean rows only."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.stats

from training.config import build_config
from training.lab import ledger, results
from training.lab import statistics as st

DATASET = "maze2d-umaze-dense"


# ------------------------------------------------------------------------------ statistics
def test_welch_t_test_is_the_unequal_variance_test_computed_by_hand():
    x, y = [1.0, 2.0, 3.0, 4.0], [2.0, 4.0, 6.0, 8.0, 10.0]
    vx, vy = np.var(x, ddof=1) / 4, np.var(y, ddof=1) / 5  # 1.667/4, 10/5
    t = (2.5 - 6.0) / math.sqrt(vx + vy)
    df = (vx + vy) ** 2 / (vx**2 / 3 + vy**2 / 4)  # Welch–Satterthwaite
    got_t, got_p = st.welch_t_test(x, y)
    assert got_t == pytest.approx(t) == pytest.approx(-2.2514, abs=1e-4)
    assert got_p == pytest.approx(2 * scipy.stats.t.sf(abs(t), df))
    assert got_p != pytest.approx(scipy.stats.ttest_ind(x, y).pvalue)  # not the pooled-variance test
    assert math.isnan(st.welch_t_test([3.0, 3.0], [3.0, 3.0])[1])  # nothing to test


def test_probability_of_improvement_counts_pairs_with_ties_as_half():
    assert st.probability_of_improvement([40.0, 41.0, 45.0], [30.0, 35.0]) == 1.0
    assert st.probability_of_improvement([30.0, 35.0], [40.0, 41.0, 45.0]) == 0.0
    assert st.probability_of_improvement([1.0, 2.0, 3.0], [1.0, 2.0, 3.0]) == 0.5
    # the six (x, y) pairs: 3 beats 1 and loses to 4, 4 beats 1 and ties 4, 5 beats both: 4.5 / 6
    assert st.probability_of_improvement([3.0, 4.0, 5.0], [1.0, 4.0]) == pytest.approx((1 + 0 + 1 + 0.5 + 1 + 1) / 6)
    assert st.probability_of_improvement_ci([40.0, 41.0, 45.0], [30.0, 35.0]) == (1.0, 1.0)
    lo, hi = st.probability_of_improvement_ci([3.0, 4.0, 5.0], [1.0, 4.0])
    assert 0.0 <= lo < 0.75 < hi <= 1.0


def test_iqm_is_the_mean_of_the_middle_half():
    assert st.iqm([1.0, 2.0, 3.0, 4.0, 100.0]) == pytest.approx(3.0)  # one seed cut from each end
    assert st.iqm(np.arange(1.0, 9.0)) == pytest.approx(4.5)  # 3, 4, 5, 6
    lo, hi = st.iqm_ci([1.0, 2.0, 3.0, 4.0, 100.0])
    assert 1.0 <= lo <= 3.0 <= hi <= 100.0


def test_difference_interval_contains_the_difference_and_narrows_with_more_seeds():
    base = np.array([-2.0, -1.0, 0.0, 1.0, 2.0])
    few = st.mean_difference_ci(base + 10.0, base)
    many = st.mean_difference_ci(np.tile(base, 8) + 10.0, np.tile(base, 8))
    assert few[0] < 10.0 < few[1] and many[0] < 10.0 < many[1]
    assert many[1] - many[0] < 0.5 * (few[1] - few[0])  # ~1/sqrt(8) as wide
    assert few[0] > 0.0  # 10 points apart with a spread of ±2: clear of zero
    lo, hi = st.mean_ci(base)
    assert -2.0 <= lo < 0.0 < hi <= 2.0


def test_bootstrap_is_reproducible_and_leaves_the_global_rng_alone():
    x, y = [44.8, 36.3, 45.7, 41.3], [35.2, 33.3, 36.2, 34.9]
    np.random.seed(123)
    before = np.random.get_state()[1].copy()
    first = st.compare(x, y)
    np.testing.assert_array_equal(np.random.get_state()[1], before)
    assert st.compare(x, y) == first
    assert st.mean_difference_ci(x, y, seed=1) != first.difference_ci  # the seed is what fixes it
    assert first.n_x == first.n_y == 4 and first.difference == pytest.approx(7.125)
    assert first.std_x == pytest.approx(np.std(x, ddof=1))  # sample std, n - 1
    with pytest.raises(ValueError, match=">= 2 seeds"):
        st.compare([1.0], [1.0, 2.0])


# -------------------------------------------------------------------------------- tables
def _row(method: str, seed: int, score: float, rev: str = "abc1234", **changes) -> dict:
    """A ledger row as `dtpro train` records it (bf16 resolved to a bool, the row's variant)."""
    cfg = build_config(dataset=DATASET, preset="cpu", method=method, seed=seed,
                       overrides=[f"{k}={v}" for k, v in changes.items()])
    if cfg.bf16 == "auto":  # a row holds the resolved bool, never "auto"
        cfg = dataclasses.replace(cfg, bf16=True)
    row = {"dataset": DATASET, "method": method, "seed": seed, "normalized_score": score, "return_mean": score,
           "train_steps": {"stage1": cfg.stage1_steps, "stage2": cfg.stage2_steps}, "wall_s": {"stage2_s": 60.0},
           "variant": cfg.hash(include_seed=False), "config": cfg.to_dict(), "git_rev": rev}
    if method == "dtpro":
        row |= {"normalized_score_zeroed_z": score / 2, "normalized_score_shuffled_z": score / 4}
    return row


def _fixture() -> list[dict]:
    fp32 = {"bf16": "false"}
    return [
        *(_row("dt", s, v, **fp32) for s, v in enumerate((30.0, 31.0, 32.0))),
        *(_row("dtpro", s, v, **fp32) for s, v in enumerate((40.0, 42.0, 44.0))),
        _row("dtpro", 3, 77.7, rev="def5678-dirty", **fp32),  # an uncommitted tree: in no table
        _row("dt", 3, 66.6, rev="def5678-dirty", **fp32),
        # the same design in bf16: another variant, never in the headline
        _row("dt", 0, 20.0), _row("dt", 1, 22.0), _row("dtpro", 0, 90.0), _row("dtpro", 1, 94.0),
        # 4x plan coding: DT-Pro-only, so its DT counterpart is the default fp32 DT
        _row("dtpro", 0, 50.0, stage1_steps=8000, **fp32), _row("dtpro", 1, 52.0, stage1_steps=8000, **fp32),
    ]


def test_headline_is_the_default_variant_on_clean_rows_only():
    rows = _fixture()
    (h,) = results.headline(results.split_clean(rows)[0])
    assert h.variants == {m: build_config(dataset=DATASET, preset="cpu", method=m, overrides=["bf16=false"])
                          .hash(include_seed=False) for m in ("dt", "dtpro")}
    assert [r["normalized_score"] for r in h.dt] == [30.0, 31.0, 32.0]
    assert [r["normalized_score"] for r in h.dtpro] == [40.0, 42.0, 44.0]
    text = results.render_headline(rows)
    c = st.compare([40.0, 42.0, 44.0], [30.0, 31.0, 32.0])
    cells = results.comparison_cells(c)
    assert cells[0] == f"+11.0 [{c.difference_ci[0]:+.1f}, {c.difference_ci[1]:+.1f}]"
    assert cells[2] == "1.00 [1.00, 1.00]"  # every DT-Pro seed beats every DT seed
    assert (f"| {DATASET} | 3 / 3 | 31.0 ± 1.0 | 42.0 ± 2.0 | 42.0 [{c.iqm_x_ci[0]:.1f}, {c.iqm_x_ci[1]:.1f}] | "
            f"{' | '.join(cells)} | 21.0 ± 1.0 / 10.5 ± 0.5 (3/3) | abc1234 |") in text
    assert "77.7" not in text and "66.6" not in text and "90.0" not in text and "50.0" not in text
    assert f"{len(rows)} rows" in text and "2 of the ledger's" in text and "2 of them are of the variants above" in text
    assert "Welch" in text and "Mann–Whitney" in text and "sample std (n − 1)" in text  # the note says what each is


def test_a_dataset_without_two_clean_seeds_of_both_defaults_is_not_in_the_headline(monkeypatch):
    rows = [r for r in _fixture() if not (r["method"] == "dt" and r["seed"] in (1, 2))]  # one fp32 DT seed left
    assert results.headline(results.split_clean(rows)[0]) == []
    text = results.render_headline(rows)
    assert "no dataset has ≥ 2 clean seeds" in text and "**Not listed**" in text and DATASET in text.split("Not listed")[1]
    # a changed default (here: dropout off) is a new variant: the old default's rows leave the headline
    monkeypatch.setattr(results, "DEFAULT_OVERRIDES", ("bf16=false", "attn_dropout=0.0", "resid_dropout=0.0"))
    assert results.headline(results.split_clean(_fixture())[0]) == []


def test_every_variant_table_compares_each_dtpro_group_with_the_dt_trained_like_it():
    clean = results.split_clean(_fixture())[0]
    table = results.render_table(clean, comparisons=True)
    lines = {ln.split(" | ")[10].strip("`").split("`")[0]: ln for ln in table.splitlines() if ln.startswith(f"| {DATASET}")}
    default_dt, default_dtpro = (results.default_variant(DATASET, m) for m in ("dt", "dtpro"))
    bf16_dt = _row("dt", 0, 0.0)["variant"]
    assert f"`{default_dtpro}` (default)" in lines[default_dtpro] and f"`{default_dt}` (default)" in lines[default_dt]
    assert f"| `{default_dt}` (3) | {' | '.join(results.comparison_cells(st.compare([40, 42, 44], [30, 31, 32])))} |" \
        in lines[default_dtpro]
    # bf16 DT-Pro against bf16 DT, never against the fp32 DT
    bf16_dtpro = _row("dtpro", 0, 0.0)["variant"]
    assert f"| `{bf16_dt}` (2) | {' | '.join(results.comparison_cells(st.compare([90, 94], [20, 22])))} |" in lines[bf16_dtpro]
    # stage1_steps is read by DT-Pro only: the 8000-step variant compares with the default DT
    long = _row("dtpro", 0, 0.0, stage1_steps=8000, bf16="false")["variant"]
    assert f"| `{default_dt}` (3) |" in lines[long]
    assert lines[bf16_dt].endswith("| — | — | — | — |")  # DT rows have no comparison
    assert "77.7" not in table


def test_results_command_writes_the_headline_readme_the_doc_and_the_seed_plot(tmp_path, capsys):
    from dtpro_cli.main import main as cli_main

    led = tmp_path / "ledger.jsonl"
    for r in _fixture():
        ledger.append({k: v for k, v in r.items() if k != "git_rev"}, led, rev=r["git_rev"])
    readme = tmp_path / "README.md"
    readme.write_text(f"# x\n{ledger.README_START}\nold\n{ledger.README_END}\ntail\n")
    assert cli_main(["results", "--ledger", str(led), "--readme", str(readme)]) == 0
    text = readme.read_text()
    block = text.split(ledger.README_START)[1].split(ledger.README_END)[0]
    assert f"| {DATASET} | 3 / 3 | 31.0 ± 1.0 | 42.0 ± 2.0 |" in block
    # above it, the plain statement per regime (training/lab/query_study.py), from the same rows
    assert f"| maze, dense rewards | {DATASET} | 31.0 ± 1.0 (n=3) | – | 42.0 ± 2.0 (n=3) |" in block
    assert block.index("Where DT-Pro helps, per regime") < block.index(f"| {DATASET} | 3 / 3 |")
    assert "| method |" not in block and "94.0" not in block  # one headline table, not every variant
    assert "[docs/results.md](docs/results.md)" in block and "old" not in text and text.endswith("tail\n")
    doc = (tmp_path / "docs" / "results.md").read_text()
    assert f"| {DATASET} | 3 / 3 | 31.0 ± 1.0 |" in doc and "| DT variant (seeds) |" in doc and "92.0 ± 2.8" in doc
    assert "77.7" not in doc and "66.6" not in doc
    assert "![results-maze2d-umaze-dense](figures/results-maze2d-umaze-dense.png)" in doc
    png = tmp_path / "docs" / "figures" / f"results-{DATASET}.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert f"| {DATASET} | 3 / 3 |" in capsys.readouterr().out  # stdout: the headline


def test_a_checkout_with_the_ledger_at_its_old_place_is_told_where_it_went(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    (tmp_path / "benchmarks").mkdir()
    (tmp_path / "benchmarks" / "ledger.jsonl").write_text('{"dataset": "d"}\n')
    with pytest.raises(ledger.LedgerMovedError, match=r"benchmarks/ledger.jsonl exists.*results/ledger.jsonl"):
        ledger.load(ledger.LEDGER)
    with pytest.raises(ledger.LedgerMovedError):
        ledger.append({}, ledger.LEDGER)
    assert ledger.load(tmp_path / "elsewhere.jsonl") == []  # any other ledger is read as before
