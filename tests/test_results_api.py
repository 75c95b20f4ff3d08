"""Bad input to the results, report and logging functions (results.py, report.py,
logging.py): a ValueError or TypeError naming the argument, the row or the file, checked
before anything is written."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from i2ris_torch.config import load_config
from i2ris_torch.logging import final_metrics, run_hparams
from i2ris_torch.report import fig4, results_markdown, summary_rows
from i2ris_torch.results import (
    CSV_COLUMNS,
    check_output_file,
    check_plain_name,
    make_run_dir,
    read_results_csv,
    write_results_csv,
)

ROOT = Path(__file__).resolve().parents[1]
SMOKE = ROOT / "configs" / "smoke.yaml"


def _row(**changes: Any) -> dict[str, Any]:
    row: dict[str, Any] = {key: 1.0 for key in CSV_COLUMNS}
    row.update(controller="MPPI", reference="star", repeat=0, seed=0, dropped=0,
               skipped_updates=0)
    row.update(changes)
    return row


def _without(key: str) -> dict[str, Any]:
    row = _row()
    del row[key]
    return row


BAD_ROW_CALLS = [
    # (id, call with rows, exception, message start)
    ("write: no reference", lambda p: write_results_csv(p, [{"controller": "x"}]), ValueError,
     r"rows\[0\] has no 'reference'; a result row needs every column"),
    ("write: not a mapping", lambda p: write_results_csv(p, [_row(), 5]), TypeError,
     r"rows\[1\] must be a mapping"),
    ("write: None rows", lambda p: write_results_csv(p, None), TypeError,
     "rows must be a sequence of result rows"),
    ("markdown: no repeat", lambda p: results_markdown(load_config(SMOKE), [_without("repeat")]),
     ValueError, r"rows\[0\] has no 'repeat'"),
    ("markdown: no cfg", lambda p: results_markdown(None, [_row()]), TypeError,
     "cfg must be a RunConfig, got NoneType"),
    ("summary: no ratio", lambda p: summary_rows([_row(), _without("ratio_yaw")]), ValueError,
     r"rows\[1\] has no 'ratio_yaw'"),
    ("final_metrics: controller only", lambda p: final_metrics([{"controller": "a"}]),
     ValueError, r"rows\[0\] has no 'ratio_pitch'; a result row needs the keys"),
    ("run_hparams: None", lambda p: run_hparams(None), TypeError,
     "cfg must be a RunConfig, got NoneType"),
    ("fig4: no references", lambda p: fig4({}, {}, []), ValueError, "references is empty"),
    ("fig4: list of references", lambda p: fig4([], {}, []), TypeError,
     "references must be a mapping"),
]


@pytest.mark.parametrize("call,exc,msg", [c[1:] for c in BAD_ROW_CALLS],
                         ids=[c[0] for c in BAD_ROW_CALLS])
def test_bad_rows_and_configs_are_named(call, exc, msg, tmp_path):
    path = tmp_path / "results.csv"
    with pytest.raises(exc, match=f"^{msg}"):
        call(path)
    assert list(tmp_path.iterdir()) == []  # nothing written, no temporary file left


def test_valid_rows_still_report():
    cfg = load_config(SMOKE)
    rows = [_row(), _row(repeat=1, rmse_pitch=2.0)]
    assert "| star | MPPI | 1.500 ± 0.707 |" in results_markdown(cfg, rows)
    assert results_markdown(cfg, []).endswith("No episode finished.\n")
    assert final_metrics(rows)["hparam/MPPI/ratio_pitch"] == 1.0
    assert run_hparams(cfg)["mppi.num_samples"] == cfg.mppi.num_samples


def test_a_diverged_episode_is_reported_not_left_out():
    """An episode whose RMSE and ratio are inf was left out of the mean without a word, and
    the worst ratio was that of the others."""
    cfg = load_config(SMOKE)
    rows = [_row(ratio_pitch=3.0), _row(repeat=1, rmse_pitch=float("inf"),
                                        ratio_pitch=float("inf"))]
    md = results_markdown(cfg, rows)
    assert "| star | MPPI | 1.000 ± 0.000 (1 of 2 not finite) | 1.000 ± 0.000 | " \
           "3.00 ± 0.00 (1 of 2 not finite) |" in md
    assert "| MPPI | inf | 1.000 |" in md
    (summary,) = summary_rows(rows)
    assert (summary["n"], summary["ratio_pitch"].n, summary["ratio_pitch"].nonfinite) == (2, 1, 1)
    # TensorBoard's hparams: the mean of the finite ones, and the count of the others.
    metrics = final_metrics(rows)
    assert metrics["hparam/MPPI/ratio_pitch"] == 3.0
    assert metrics["hparam/MPPI/nonfinite_ratios"] == 1.0


def test_write_results_csv_refuses_a_folder(tmp_path):
    with pytest.raises(ValueError, match=f"^{tmp_path}: is a folder"):
        write_results_csv(tmp_path, [_row()])
    assert list(tmp_path.iterdir()) == []
    write_results_csv(str(tmp_path / "r.csv"), [_row()])  # a str path is fine
    assert read_results_csv(tmp_path / "r.csv")[0]["reference"] == "star"


def test_read_results_csv_refuses_an_extra_field(tmp_path):
    path = tmp_path / "results.csv"
    write_results_csv(path, [_row(), _row(repeat=1)])
    header, first, second = path.read_text().splitlines()
    path.write_text(f"{header}\n{first}\n{second},9\n")
    with pytest.raises(ValueError, match=rf"^{path}: line 3 has 1 field\(s\) more than the "
                                         rf"{len(CSV_COLUMNS)} columns$"):
        read_results_csv(path)


@pytest.mark.parametrize("call,arg", [(read_results_csv, "path"),
                                      (check_output_file, "--out"),
                                      (lambda p: write_results_csv(p, []), "path")],
                         ids=["read_results_csv", "check_output_file", "write_results_csv"])
def test_none_as_a_path_names_the_argument(call, arg):
    with pytest.raises(TypeError, match=rf"^{arg} must be a path \(str or os.PathLike\), "
                                        r"got NoneType$"):
        call(None)


@pytest.mark.parametrize("name", ["../../escape", "a/b", "a\\b", "..", "", " "])
def test_make_run_dir_keeps_the_run_folder_inside_root(name, tmp_path):
    root = tmp_path / "runs" / "deep"
    with pytest.raises(ValueError, match="^name .*: must be a plain folder name"):
        make_run_dir(root, name)
    with pytest.raises(ValueError, match="^--study .*: must be a plain folder name"):
        check_plain_name(name, "--study")
    assert list(tmp_path.iterdir()) == []  # no folder made, inside root or out of it


def test_make_run_dir_names_a_root_that_is_a_file(tmp_path):
    (tmp_path / "a_file").write_text("x")
    for root in (tmp_path / "a_file", tmp_path / "a_file" / "below"):
        with pytest.raises(ValueError, match=f"^--root {root}: {tmp_path / 'a_file'} is a "
                                             f"file, not a folder$"):
            make_run_dir(root, "run")
    made = make_run_dir(tmp_path / "new" / "root", "run.v2")
    assert made.is_dir() and made.parent == tmp_path / "new" / "root"
    assert made.name.startswith("run.v2-")


def test_an_untimed_run_reports_its_time_ratio_as_n_a():
    """Before, timing_episodes: 0 printed 'nan×' where every other empty cell says 'n/a'."""
    cfg = load_config(SMOKE)
    nan = float("nan")
    rows = [_row(controller=c, repeat=r, ms_per_step=nan) for c in ("MPPI", "MPC")
            for r in (0, 1)]
    md = results_markdown(cfg, rows)
    assert "nan×" not in md and "| star | MPPI | n/a |" in md
    timed = [dict(r, ms_per_step=2.0 if r["controller"] == "MPC" else 1.0) for r in rows]
    assert "| star | MPPI | 2.0× |" in results_markdown(cfg, timed)
