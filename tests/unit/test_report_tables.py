"""The report on a hand-made fixture results set: tidy frame, Table 1, Table 2, files, CLI, refusals.

tests/fixtures/report holds TCP and DTCP x training seeds 0, 1 x evaluation seeds 0, 1 x 3 routes and a
rule-based expert folder without tags. Scores (DS = RC x IP) per (eval seed; routes a_clear, a_rain, b_clear):

    tcp  s0: e0 100, 50, 60   e1 70, 40, 100   (mean 70)      dtcp s0: e0 100, 80, 100  e1 100, 40, 60  (80)
    tcp  s1: e0 60, 40, 100   e1 100, 20, 40   (mean 60)      dtcp s1: e0 70, 60, 100   e1 100, 50, 40  (70)
    rule_based: e0 100, 100, 100   e1 100, 70, 100

Route lengths 1000, 500, 2000 m (km driven = RC / 100 x length); tcp s1 crashed on a_rain under eval seed 1.
"""

from __future__ import annotations

import json
import logging
import math
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pandas as pd
import pytest
from typer.testing import CliRunner

from dtcp_bench.cli import app
from dtcp_bench.errors import DtcpBenchError
from dtcp_bench.report.build import build_report
from dtcp_bench.report.load import ReportError, load_results, load_runs
from dtcp_bench.report.tables import latex_escape, to_latex, to_markdown

FIXTURES = Path(__file__).resolve().parents[1] / "fixtures" / "report"
FOLDERS = [FIXTURES / name for name in ("tcp_s0", "tcp_s1", "dtcp_s0", "dtcp_s1", "rule_based")]
SQRT50 = math.sqrt(50.0)  # std (ddof=1) of two run means 10 apart
EXPECTED_FILES = {
    "report.md",
    "stats.json",
    *(
        f"tables/{n}.{ext}"
        for n in ("scores", "infractions", "ds_by_town", "ds_by_weather", "statistics", "runs", "design_plan")
        for ext in ("csv", "tex")
    ),
    *(f"figures/{n}.png" for n in ("scores", "ds_by_town", "ds_by_weather", "paired_difference")),
}


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("report")
    build_report(FOLDERS, out, n_boot=500, seed=0)
    return out


def _copy(tmp_path: Path, *names: str) -> list[Path]:
    out = []
    for name in names:
        shutil.copytree(FIXTURES / name, tmp_path / name)
        out.append(tmp_path / name)
    return out


# ------------------------------------------------------------------------------------------------------------
# Tidy frame
# ------------------------------------------------------------------------------------------------------------


def test_tidy_frame_has_one_row_per_finished_run() -> None:
    frame = load_results(FOLDERS)
    assert len(frame) == 5 * 2 * 3  # the "Started" markers of tcp_s0 are superseded by finished lines
    assert frame.groupby(["method", "train_seed"], dropna=False).size().to_dict() == {
        ("dtcp", 0): 6,
        ("dtcp", 1): 6,
        ("rule_based", pd.NA): 6,
        ("tcp", 0): 6,
        ("tcp", 1): 6,
    }
    expert = frame[frame["method"] == "rule_based"]
    assert expert["train_seed"].isna().all() and (expert["role"] == "expert").all()  # no tags: agent name
    crashed = frame[frame["failed"]]
    assert crashed[["method", "train_seed", "eval_seed", "route_id"]].values.tolist() == [
        ["tcp", 1, 1, "route_a_rain"]
    ]
    row = frame[
        (frame["method"] == "tcp") & (frame["train_seed"] == 1) & (frame["route_id"] == "route_b_clear")
    ]
    row = row[row["eval_seed"] == 1].iloc[0]
    assert (row["ds"], row["rc"], row["ip"], row["km"]) == (40.0, 80.0, 0.5, 1.6)
    assert (row["town"], row["weather"], row["suite"]) == ("town_b", "ClearNoon", "fixture")
    assert (row["collisions_pedestrian"], row["route_timeout"], row["collisions_vehicle"]) == (1, 1, 0)


# ------------------------------------------------------------------------------------------------------------
# Tables and files
# ------------------------------------------------------------------------------------------------------------


def test_report_writes_the_expected_files(report_dir: Path) -> None:
    written = {p.relative_to(report_dir).as_posix() for p in report_dir.rglob("*") if p.is_file()}
    assert written == EXPECTED_FILES
    md = (report_dir / "report.md").read_text()
    for fig in ("scores", "ds_by_town", "ds_by_weather", "paired_difference"):
        assert f"](figures/{fig}.png)" in md
    assert "## How large a study must be to detect 5 DS" in md
    assert "MDE <= 5 DS needs R >= " in md


def test_table1_says_which_expert_each_student_learned_from(tmp_path: Path) -> None:
    folders = _copy(tmp_path, "rule_based", "tcp_s0", "tcp_s1", "dtcp_s0", "dtcp_s1")
    for folder in folders[1:]:  # a study tags its students with their demonstrator
        manifest = json.loads((folder / "manifest.json").read_text())
        manifest["tags"]["demonstrator"] = "roach" if folder.name.startswith("dtcp") else "rule_based_beta"
        (folder / "manifest.json").write_text(json.dumps(manifest))
    build_report(folders, tmp_path / "out", n_boot=100, seed=0)
    table1 = (tmp_path / "out" / "report.md").read_text().split("## Table 1")[1].split("## Table 2")[0]
    assert "| Method | DS | RC | IP | Learned from | Runs |" in table1
    rows = {line.split(" | ")[0].lstrip("| "): line.split(" | ")[4] for line in table1.splitlines()[4:7]}
    assert rows == {"Rule-based expert": "—", "TCP": "rule_based_beta", "DTCP": "roach"}
    assert load_results(folders[1:2])["demonstrator"].unique().tolist() == ["rule_based_beta"]
    # without the tag (results from before it), no column
    plain = tmp_path / "plain"
    build_report(FOLDERS, plain, n_boot=100, seed=0)
    assert "Learned from" not in (plain / "report.md").read_text()


def test_table1_mean_std_over_training_seeds_experts_first(report_dir: Path) -> None:
    t = pd.read_csv(report_dir / "tables" / "scores.csv").set_index("method")
    assert list(t.index) == ["rule_based", "tcp", "dtcp"]
    # TCP: runs 70, 60; RC 490/6, 440/6; IP 5.3/6, 5.1/6
    assert t.loc["tcp", "ds_mean"] == pytest.approx(65.0) and t.loc["tcp", "ds_std"] == pytest.approx(SQRT50)
    assert t.loc["tcp", "rc_mean"] == pytest.approx(77.5)
    assert t.loc["tcp", "rc_std"] == pytest.approx((50 / 6) / math.sqrt(2))
    assert t.loc["tcp", "ip_mean"] == pytest.approx(10.4 / 12)
    assert t.loc["tcp", "ip_std"] == pytest.approx((0.2 / 6) / math.sqrt(2))
    # DTCP: runs 80, 70; RC 520/6, 510/6; IP 5.6/6, 5.1/6
    assert t.loc["dtcp", "ds_mean"] == pytest.approx(75.0) and t.loc["dtcp", "ds_std"] == pytest.approx(
        SQRT50
    )
    assert t.loc["dtcp", "rc_mean"] == pytest.approx(1030 / 12)
    assert t.loc["dtcp", "ip_mean"] == pytest.approx(10.7 / 12)
    # The expert: one run, std over the evaluation seeds' means (100, 90).
    assert t.loc["rule_based", "ds_mean"] == pytest.approx(95.0)
    assert t.loc["rule_based", "ds_std"] == pytest.approx(SQRT50)
    assert t.loc["rule_based", "ip_mean"] == pytest.approx(0.95)
    assert (
        t.loc["rule_based", "std_over"] == "evaluation seeds" and t.loc["tcp", "std_over"] == "training seeds"
    )
    assert t["runs"].to_dict() == {"rule_based": 1, "tcp": 2, "dtcp": 2}
    md = (report_dir / "report.md").read_text()
    assert (
        "| Rule-based expert | 95.00 ± 7.07 | 100.00 ± 0.00 | 0.950 ± 0.071 | 1 | 2 evaluation seeds |" in md
    )
    assert "| TCP | 65.00 ± 7.07 | 77.50 ± 5.89 | 0.867 ± 0.024 | 2 | 2 training seeds |" in md
    assert "| DTCP | 75.00 ± 7.07 | 85.83 ± 1.18 | 0.892 ± 0.059 | 2 | 2 training seeds |" in md


def test_table2_infractions_per_km_are_total_count_over_total_km(report_dir: Path) -> None:
    t = pd.read_csv(report_dir / "tables" / "infractions.csv").set_index("method")
    # TCP km: s0 1 + .25 + 2 + 1 + .2 + 2, s1 1 + .2 + 2 + 1 + .1 + 1.6 = 12.35
    tcp_km = 12.35
    assert t.loc["tcp", "km"] == pytest.approx(tcp_km)
    expected_tcp = {"collisions_vehicle": 2, "collisions_pedestrian": 1, "red_light": 1, "route_dev": 1}
    expected_tcp |= {"route_timeout": 3, "vehicle_blocked": 0, "stop_infraction": 0, "outside_route_lanes": 0}
    for key, count in expected_tcp.items():
        assert t.loc["tcp", key] == pytest.approx(count / tcp_km), key
    dtcp_km = 6.6 + 6.55
    assert t.loc["dtcp", "km"] == pytest.approx(dtcp_km)
    assert t.loc["dtcp", "vehicle_blocked"] == pytest.approx(2 / dtcp_km)
    assert t.loc["dtcp", "stop_infraction"] == pytest.approx(1 / dtcp_km)
    assert t.loc["rule_based", "km"] == pytest.approx(7.0)
    assert t.loc["rule_based", "red_light"] == pytest.approx(1 / 7.0)
    assert t.loc["rule_based", "collisions_vehicle"] == 0.0


def test_breakdowns_per_town_and_weather(report_dir: Path) -> None:
    town = pd.read_csv(report_dir / "tables" / "ds_by_town.csv").set_index(["method", "town"])
    assert town.loc[("tcp", "town_a"), "mean"] == pytest.approx(
        60.0
    )  # runs (100+50+70+40)/4, (60+40+100+20)/4
    assert town.loc[("tcp", "town_a"), "std"] == pytest.approx(SQRT50)
    assert town.loc[("dtcp", "town_b"), "mean"] == pytest.approx(75.0)
    weather = pd.read_csv(report_dir / "tables" / "ds_by_weather.csv").set_index(["method", "weather"])
    assert weather.loc[("tcp", "HardRainNight"), "mean"] == pytest.approx(37.5)
    assert weather.loc[("rule_based", "HardRainNight"), "mean"] == pytest.approx(85.0)


def test_stats_json_holds_the_paired_study(report_dir: Path) -> None:
    s = json.loads((report_dir / "stats.json").read_text())
    c = s["analysis"]["comparison"]
    ds = c["paired_difference"]["ds"]
    # per route: DTCP (92.5, 57.5, 75) - TCP (82.5, 37.5, 75)
    assert ds["per_route"] == pytest.approx([10.0, 20.0, 0.0]) and ds["mean"] == pytest.approx(10.0)
    assert c["routes"] == ["route_a_clear", "route_a_rain", "route_b_clear"]
    assert ds["ci"]["low"] <= 10.0 <= ds["ci"]["high"]
    # run means DTCP (80, 70) vs TCP (70, 60): 3 wins and a tie of 4 pairs
    assert c["probability_of_improvement_ds"]["value"] == 0.875
    assert c["verdict"]["status"] == "not resolved"
    assert c["mde_ds"]["value"] > 0
    assert s["analysis"]["methods"]["rule_based"]["variance_split_ds"]["var_train"] is None  # NaN -> null
    md = (report_dir / "report.md").read_text()
    assert c["verdict"]["sentence"] in md


def test_report_is_deterministic_for_a_seed(tmp_path: Path, report_dir: Path) -> None:
    build_report(FOLDERS, tmp_path, n_boot=500, seed=0)
    for rel in sorted(EXPECTED_FILES):
        assert (tmp_path / rel).read_bytes() == (report_dir / rel).read_bytes(), rel


def test_report_without_dtcp_says_so_and_invents_nothing(tmp_path: Path) -> None:
    path = build_report([FIXTURES / "tcp_s0", FIXTURES / "rule_based"], tmp_path / "out", n_boot=100)
    md = path.read_text()
    assert "Undetermined: no interval for DTCP − TCP: no results for 'dtcp'" in md
    assert not (tmp_path / "out" / "figures" / "paired_difference.png").exists()
    s = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert s["analysis"]["comparison"]["paired_difference"]["ds"]["mean"] is None
    one_seed = s["analysis"]["methods"]["tcp"]["mean_std"]["ds"]  # one training run: spread over eval seeds
    assert (one_seed["over"], one_seed["std"]) == ("evaluation seeds", 0.0)  # eval seed means 70, 70
    assert s["analysis"]["methods"]["tcp"]["variance_split_ds"]["var_train"] is None


def test_markdown_and_latex_writers() -> None:
    t = pd.DataFrame({"Method": ["a|b", "c_d"], "DS": ["1.00 ± 0.50", "2 × 3 ≈ 6"]})
    assert to_markdown(t) == "| Method | DS |\n| --- | --- |\n| a\\|b | 1.00 ± 0.50 |\n| c_d | 2 × 3 ≈ 6 |\n"
    tex = to_latex(t, caption="50% of runs", label="tab:x")
    assert r"\caption{50\% of runs}" in tex and r"\label{tab:x}" in tex
    assert r"c\_d & 2 $\times$ 3 $\approx$ 6 \\" in tex and r"1.00 $\pm$ 0.50" in tex
    assert latex_escape("DTCP − TCP > 0") == r"DTCP $-$ TCP $>$ 0"


# ------------------------------------------------------------------------------------------------------------
# CLI
# ------------------------------------------------------------------------------------------------------------


def test_cli_report_prints_tables_and_path(tmp_path: Path) -> None:
    out = tmp_path / "cli"
    result = CliRunner().invoke(app, ["report", *map(str, FOLDERS), "--out", str(out), "--n-boot", "200"])
    assert result.exit_code == 0, result.output
    assert "| TCP | 65.00 ± 7.07 |" in result.output
    assert f"report: {out / 'report.md'}" in result.output
    assert (out / "stats.json").is_file()


def test_cli_report_error_exits_2(tmp_path: Path) -> None:
    result = CliRunner().invoke(app, ["report", str(tmp_path / "nowhere"), "--out", str(tmp_path / "o")])
    assert result.exit_code == 2
    assert "error:" in result.stderr and "nowhere" in result.stderr


# ------------------------------------------------------------------------------------------------------------
# Refusals and warnings
# ------------------------------------------------------------------------------------------------------------


def test_folder_without_manifest_names_the_file(tmp_path: Path) -> None:
    (folder,) = _copy(tmp_path, "tcp_s0")
    (folder / "manifest.json").unlink()
    with pytest.raises(ReportError, match=r"tcp_s0/manifest\.json.*no such file"):
        load_results([folder])


def test_folder_without_records_names_the_file(tmp_path: Path) -> None:
    (folder,) = _copy(tmp_path, "tcp_s0")
    (folder / "records.jsonl").unlink()
    with pytest.raises(ReportError, match=r"tcp_s0/records\.jsonl"):
        load_results([folder])


def test_unparsable_manifest_names_the_file(tmp_path: Path) -> None:
    (folder,) = _copy(tmp_path, "tcp_s0")
    (folder / "manifest.json").write_text("{not json")
    with pytest.raises(ReportError, match=r"manifest\.json.*expected valid JSON"):
        load_results([folder])


def test_manifest_without_agent_name_names_the_key(tmp_path: Path) -> None:
    (folder,) = _copy(tmp_path, "tcp_s0")
    (folder / "manifest.json").write_text(json.dumps({"suite": {"name": "x"}, "seeds": [0]}))
    with pytest.raises(ReportError, match=r"manifest\.json: key 'agent\.name'"):
        load_results([folder])


def test_unparsable_record_line_names_file_and_line(tmp_path: Path) -> None:
    (folder,) = _copy(tmp_path, "tcp_s1")
    lines = (folder / "records.jsonl").read_text().splitlines()
    lines[1] = lines[1][:40]
    (folder / "records.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(ReportError, match=r"tcp_s1/records\.jsonl: key 'line 2': expected one JSON object"):
        load_results([folder])


def test_record_without_a_score_names_the_key(tmp_path: Path) -> None:
    (folder,) = _copy(tmp_path, "tcp_s1")
    lines = (folder / "records.jsonl").read_text().splitlines()
    rec = json.loads(lines[0])
    del rec["scores"]["score_composed"]
    lines[0] = json.dumps(rec)
    (folder / "records.jsonl").write_text("\n".join(lines) + "\n")
    with pytest.raises(ReportError, match=r"records\.jsonl: key 'record 1 .*scores\.score_composed'"):
        load_results([folder])


def test_same_run_twice_is_refused(tmp_path: Path) -> None:
    (copy,) = _copy(tmp_path, "tcp_s0")
    with pytest.raises(ReportError, match=r"already loaded from .*tcp_s0.*Pass each results folder once"):
        load_results([FIXTURES / "tcp_s0", copy])


def test_errors_are_in_the_hierarchy(tmp_path: Path) -> None:
    with pytest.raises(DtcpBenchError, match="nowhere"):
        load_results([tmp_path / "nowhere"])
    with pytest.raises(DtcpBenchError, match="n_boot"):
        build_report(FOLDERS, tmp_path / "o", n_boot=0)


def test_torn_last_line_is_skipped_with_a_warning(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    (folder,) = _copy(tmp_path, "dtcp_s0")
    with (folder / "records.jsonl").open("a") as f:
        f.write('{"route_id": "route_a_clear", "ind')
    with caplog.at_level(logging.WARNING):
        assert len(load_results([folder])) == 6
    assert "torn last line" in caplog.text


def test_incomplete_folder_is_warned_and_reported(tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    folders = _copy(tmp_path, "tcp_s0", "tcp_s1", "dtcp_s0", "dtcp_s1")
    records = folders[1] / "records.jsonl"
    lines = records.read_text().splitlines()
    records.write_text("\n".join(lines[1:]) + "\n")  # tcp s1: route_a_clear under eval seed 0 never ran
    with caplog.at_level(logging.WARNING):
        runs = load_runs(folders).runs
    assert "incomplete: 5 of 6" in caplog.text
    assert [r.complete for r in runs] == [True, False, True, True]
    md = build_report(folders, tmp_path / "out", n_boot=100).read_text()
    assert "**Incomplete folders**" in md and "tcp_s1: 5 of 6" in md
    assert "TCP: 1 route(s) not finished in every run: route_a_clear" in md
    s = json.loads((tmp_path / "out" / "stats.json").read_text())
    assert s["analysis"]["comparison"]["routes"] == ["route_a_rain", "route_b_clear"]


# ------------------------------------------------------------------------------------------------------------
# Import rule
# ------------------------------------------------------------------------------------------------------------


def test_report_needs_neither_torch_nor_gymnasium(tmp_path: Path) -> None:
    """With torch, gymnasium and highway_env unimportable, a whole report still builds."""
    code = textwrap.dedent(
        f"""
        import importlib.abc, sys
        class Block(importlib.abc.MetaPathFinder):
            def find_spec(self, name, path=None, target=None):
                if name.split('.')[0] in ('torch', 'gymnasium', 'highway_env'):
                    raise ImportError('blocked: ' + name)
                return None
        sys.meta_path.insert(0, Block())
        from dtcp_bench.report import build_report
        build_report({[str(f) for f in FOLDERS]!r}, {str(tmp_path)!r}, n_boot=50)
        """
    )
    subprocess.run([sys.executable, "-c", code], check=True)
    assert (tmp_path / "report.md").is_file()


def test_diversity_sweep_table_orders_lambda_and_matches_the_model_preset() -> None:
    import pandas as pd

    from dtcp_bench.models.config import DTCP_DIVERSITY_WEIGHT
    from dtcp_bench.report.build import DTCP_PRESET_LAMBDA, diversity_sweep_table, format_diversity_sweep

    assert DTCP_PRESET_LAMBDA == DTCP_DIVERSITY_WEIGHT
    row = {"label": "x", "runs": 2, "ds_mean": 50.0, "ds_std": 1.0, "rc_mean": 60.0, "rc_std": 2.0}
    row |= {"ip_mean": 0.8, "ip_std": 0.01}
    scores = pd.DataFrame([{"method": m, **row} for m in ("rule_based", "tcp", "dtcp")])
    assert diversity_sweep_table(scores) is None  # no sweep run: no table
    scores = pd.DataFrame([{"method": m, **row} for m in ("tcp", "dtcp", "dtcp_l0.5", "dtcp_l5e-06")])
    sweep = diversity_sweep_table(scores)
    assert sweep is not None
    assert sweep["lambda_div"].tolist() == [0.5, 5e-5, 5e-6, 0.0]
    shown = format_diversity_sweep(sweep)
    assert shown["λ_div"].tolist() == ["0.5", "5e-05", "5e-06", "0"]
    assert shown["DS"][0] == "50.00 ± 1.00"
