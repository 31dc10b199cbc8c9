"""The score-vs-budget figure: which rows are budget points, and the PNG that `dtpro results` draws."""

from __future__ import annotations

from training.config import build_config
from training.lab.budget_study import budget_points, draw_budget_figures

DS = "maze2d-medium-dense"


def _row(method: str, seed: int, score: float, **overrides) -> dict:
    cfg = build_config(dataset=DS, preset="cpu", method=method,
                       overrides=["bf16=false"] + [f"{k}={v}" for k, v in overrides.items()])
    cfg = cfg.to_dict() | {"seed": seed}
    variant = build_config(dataset=DS, preset="cpu", method=method,
                           overrides=["bf16=false"] + [f"{k}={v}" for k, v in overrides.items()]).hash(include_seed=False)
    return {"dataset": DS, "method": method, "seed": seed, "variant": variant, "git_rev": "abc1234",
            "normalized_score": score, "config": cfg}


def test_budget_points_are_the_default_design_differing_in_stage2_steps_only(tmp_path):
    rows = [_row("dt", s, 10.0 + s) for s in range(3)] + [_row("dtpro", s, 12.0 + s) for s in range(3)]
    rows += [_row("dt", 0, 20.0, stage2_steps=16000), _row("dtpro", 0, 30.0, stage2_steps=16000)]
    # another key changed as well: not a point of the budget curve
    rows += [_row("dtpro", 1, 99.0, stage2_steps=16000, n_layers=4)]
    points = budget_points(rows, DS)
    assert list(points) == ["fp32"]
    fp32 = points["fp32"]
    assert sorted(fp32["dtpro"]) == [4000 * 64, 16000 * 64] and sorted(fp32["dt"]) == [4000 * 64, 16000 * 64]
    assert [r["normalized_score"] for r in fp32["dtpro"][16000 * 64]] == [30.0]
    assert len(fp32["dt"][4000 * 64]) == 3

    written = draw_budget_figures(rows, [DS], tmp_path)
    assert [p.name for p in written] == [f"budget-{DS}-fp32.png"]
    assert written[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_no_figure_without_a_second_budget(tmp_path):
    rows = [_row("dt", s, 10.0) for s in range(2)] + [_row("dtpro", s, 12.0) for s in range(2)]
    assert budget_points(rows, DS) == {}
    assert draw_budget_figures(rows, [DS], tmp_path) == []
