"""`pipeline bench`: the three suites end to end on the smoke budget (JSON + markdown + PNG with the expected rows),
the reuse of upstream stages between variant workspaces, and the option checks."""

from __future__ import annotations

import json
import os

import pytest

from pipeline.bench import ablation, accuracy, budgets, chain, report

pytestmark = pytest.mark.slow


def _png(path) -> bool:
    return path.is_file() and path.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bench_is_registered_with_its_three_suites(cli):
    result = cli("bench", "--help")
    assert result.exit_code == 0, result.output
    for suite in ("accuracy", "ablation", "speed"):
        assert suite in result.output
    result = cli("bench", "accuracy", "--help")
    assert result.exit_code == 0 and "--test-shapes" in result.output and "--budget" in result.output


def test_bad_options_fail_cleanly(cli, tmp_path):
    result = cli("bench", "accuracy", "--budget", "huge", "--out", tmp_path)
    assert result.exit_code == 2 and "--budget" in result.output
    result = cli("bench", "accuracy", "--budget", "smoke", "--categories", "boat", "--out", tmp_path)
    assert result.exit_code == 2 and "categories" in result.output
    result = cli("bench", "accuracy", "--budget", "smoke", "--test-shapes", str(tmp_path), "--out", tmp_path)
    assert result.exit_code == 2 and "CATEGORY=DIR" in result.output


def test_set_overrides_reach_every_variant_and_bad_keys_fail_first(cli, tmp_path):
    budget = budgets.with_sets(budgets.BUDGETS["smoke"], ["train.background_aug=0.5"])
    assert budget.sets[-1] == "train.background_aug=0.5" and budget.sets[:-1] == budgets.BUDGETS["smoke"].sets
    assert budgets.with_sets(budgets.BUDGETS["smoke"], None) is budgets.BUDGETS["smoke"]
    result = cli("bench", "ablation", "--budget", "smoke", "--set", "train.no_such_key=1", "--out", tmp_path)
    assert result.exit_code == 2 and "no_such_key" in result.output
    assert not (tmp_path / "ablation").exists()  # failed before any variant ran


def test_stage_keys_follow_the_graph():
    from pipeline.params import resolve_params

    a = chain.stage_keys(resolve_params("smoke"))
    b = chain.stage_keys(resolve_params("smoke", ["train.epochs=2"]))
    c = chain.stage_keys(resolve_params("smoke", ["prepare.num_test=5"]))
    d = chain.stage_keys(resolve_params("smoke", ["merge.top_k=2"]))
    # every stage that reads the train section, and what follows them
    assert [s for s in a if a[s] != b[s]] == ["train", "merge", "upper_bound", "evaluate", "few_shot", "supervised"]
    assert all(a[s] != c[s] for s in a)  # prepare changes everything downstream
    assert [s for s in a if a[s] != d[s]] == ["merge", "evaluate", "few_shot"]  # not the upper bound


def test_data_setting_labels_and_sets(tmp_path):
    folder = tmp_path / "pascal3d" / "car"
    folder.mkdir(parents=True)
    category, path = accuracy.parse_shape_folder(str(folder))
    assert category == "car" and path == str(folder.resolve())
    assert accuracy.parse_shape_folder(f"bus={folder}")[0] == "bus"
    s = accuracy.DataSetting("car", "clutter", test_shapes=path)
    assert s.label == "car-test_pascal3d_car-clutter"
    assert "segment.backend=grabcut" in s.sets() and f'prepare.test_shapes="{path}"' in s.sets()


@pytest.fixture(scope="module")
def accuracy_run(tmp_path_factory):
    from typer.testing import CliRunner

    from pipeline.cli import app

    out = tmp_path_factory.mktemp("bench")
    args = ["bench", "accuracy", "--budget", "smoke", "--categories", "car", "--backgrounds", "white", "--k", "2,3",
            "--out", str(out)]
    first = CliRunner().invoke(app, args)
    second = CliRunner().invoke(app, args)  # a rerun resumes: everything is reused
    return out, first, second


def test_accuracy_writes_table_1_rows(accuracy_run):
    out, first, _ = accuracy_run
    assert first.exit_code == 0, first.output
    result = json.loads((out / "accuracy.json").read_text())
    got = {(r["method"], r.get("k")) for r in result["rows"]}
    assert got == {("ours", 1), ("upper_bound", None), ("ours", 2), ("ours", 3), ("supervised", 2),
                   ("supervised", 3)}
    for r in result["rows"]:
        assert "error" not in r
        assert 0 <= r["acc30"] <= 1 and 0 <= r["acc10"] <= r["acc30"] + 1e-9 and 0 <= r["median_deg"] <= 180
        assert r["setting"] == "car-white" and r["count"] >= 3
    protocols = {r["protocol"] for r in result["rows"]}
    assert protocols == {"zero_annotation", "upper_bound", "few_shot_2", "few_shot_3", "supervised_2",
                         "supervised_3"}
    assert result["budget"]["name"] == "smoke" and result["machine"]["cpus"] >= 1
    assert result["command"].startswith("pipeline bench accuracy --budget smoke")
    md = (out / "accuracy.md").read_text()
    assert "| setting | method | 1 (zero-annotation) | 2 (few-shot) | 3 (few-shot) |" in md
    assert "| car-white | supervised classifier | – |" in md
    assert _png(out / "accuracy.png")
    # each protocol runs in its own variant; k = 3 needs a third training instance
    workspaces = {r["protocol"]: r["workspace"] for r in result["rows"]}
    assert workspaces["few_shot_2"] == "car-white-n2-few_shot2" and workspaces["few_shot_3"] == "car-white-n3-few_shot3"
    assert (out / "accuracy" / "car-white-zero" / "params.yaml").is_file()
    # the k = 2 variant shares the zero-annotation variant's data: its stages are linked, not recomputed
    state = json.loads((out / "accuracy" / "car-white-n2-few_shot2" / chain.STATE_FILE).read_text())
    assert {"prepare", "segment", "generate", "superres"} <= set(state["linked"])


def test_accuracy_rerun_reuses_everything(accuracy_run):
    out, first, second = accuracy_run
    assert second.exit_code == 0, second.output
    assert "reused" in second.output and " train " not in second.output
    a = json.loads((out / "accuracy.json").read_text())["rows"]
    assert all(r.get("acc30") is not None for r in a)


def test_ablation_tables_and_upstream_reuse(cli, tmp_path):
    result = cli("bench", "ablation", "--budget", "smoke", "--tables", "views,noise", "--out", tmp_path)
    assert result.exit_code == 0, result.output
    data = json.loads((tmp_path / "ablation.json").read_text())
    za = {(r["variable"], r["value"]) for r in data["rows"] if r["method"] == "ours"}
    budget = budgets.BUDGETS["smoke"]
    assert za == {("views per object", v) for v in budget.view_counts} | \
        {("sigma_azimuth_deg", s) for s in budget.sigma_azimuth_deg} | {("janus_p", p) for p in budget.janus_p}
    ub = {(r["variable"], r["value"]) for r in data["rows"] if r["method"] == "upper_bound"}
    assert ("views per object", 8) in ub and ("sigma_azimuth_deg", 10.0) in ub
    assert ("sigma_azimuth_deg", 0.0) not in ub  # measured once, with the default noise
    md = (tmp_path / "ablation.md").read_text()
    assert "## Table 3: views per object" in md and "## Emulator noise: Janus p" in md
    assert _png(tmp_path / "ablation.png")
    # a noise variant shares prepare/segment with the others: hard links to the same files, not copies
    suite = tmp_path / "ablation"
    noisy = next(p for p in suite.iterdir() if p.name.endswith("-noub"))
    state = json.loads((noisy / chain.STATE_FILE).read_text())
    assert "prepare" in state["linked"] and "train" not in state["linked"]
    donor = next(p for p in suite.iterdir() if p != noisy and (p / "artifacts/prepare/images.parquet").is_file()
                 and os.path.samefile(p / "artifacts/prepare/images.parquet",
                                      noisy / "artifacts/prepare/images.parquet"))
    assert donor.is_dir()


def test_rerunning_a_linked_stage_leaves_the_donor_alone(tmp_path):
    runner = chain.ChainRunner(tmp_path, say=lambda s: None)
    sets = ["prepare.num_train=2", "prepare.num_test=2", "generate.num_views=4"]
    first = runner.run("a", "smoke", sets, stop="segment")
    second = runner.run("b", "smoke", sets, stop="segment")
    assert second.reused == {"prepare": "a", "segment": "a"}
    table = "artifacts/prepare/images.parquet"
    assert os.path.samefile(first.root / table, second.root / table)
    before = (first.root / table).read_bytes()
    third = runner.run("b", "smoke", sets + ["prepare.num_test=3"], stop="prepare")
    assert third.reused == {} and not os.path.samefile(first.root / table, second.root / table)
    assert (first.root / table).read_bytes() == before


def test_speed_suite(cli, tmp_path):
    result = cli("bench", "speed", "--budget", "smoke", "--out", tmp_path)
    assert result.exit_code == 0, result.output
    data = json.loads((tmp_path / "speed.json").read_text())
    r = data["results"]
    p = r["pose_inference"]
    assert p["fast_s_per_image"]["n"] == budgets.BUDGETS["smoke"].speed_images * budgets.BUDGETS["smoke"].speed_repeats
    assert p["reference_s_per_image"]["n"] == budgets.BUDGETS["smoke"].speed_images
    assert p["speed_ratio"] == pytest.approx(p["reference_s_per_image"]["median"] / p["fast_s_per_image"]["median"])
    assert r["training"]["images_per_s"]["median"] > 0
    assert r["rasterizer"]["images_per_s_median"] > 0
    assert r["sampler"]["overhead_ms_per_step"]["median"] > 0
    md = (tmp_path / "speed.md").read_text()
    assert "speed ratio" in md and "rasteriser" in md and "sampler overhead" in md
    assert _png(tmp_path / "speed.png")


def test_tables_show_the_mean_over_aligners_beside_the_seed_drawn_one():
    za = {"table": "views", "variable": "views per object", "value": 5, "method": "ours", "median_deg": 170.0,
          "acc10": 0.0, "acc30": 0.0, "acc30_over_aligners": [0.9, 0.0, 0.96], "seconds": 1.0}
    ub = {"table": "views", "variable": "views per object", "value": 5, "method": "upper_bound", "median_deg": 9.0,
          "acc10": 0.5, "acc30": 0.95}
    result = {"command": "pipeline bench ablation", "date": "2026-12-13", "seconds": 60.0,
              "budget": {"name": "smoke", "description": "test"},
              "machine": {"processor": "x", "cpus": 2, "torch": "2.13.0", "torch_threads": 2, "omp_wait_policy": None},
              "notes": [], "rows": [za, ub]}
    md = ablation.ablation_markdown(result)
    assert "Acc30 mean over aligners" in md
    assert "| 5 | 170.0 | 0.000 | 0.000 | 0.900 | 9.0 | 0.500 | 0.950 | 1.0 |" in md
    assert report.cell(za).endswith("(0.90)") and "(" not in report.cell(ub)


def test_each_world_is_itself_whatever_the_budgets_preset(tmp_path):
    # the smoke budget's preset is the clean world: the hard world must set its knobs back, not inherit them
    from pipeline.bench.levers import world_sets
    from pipeline.params import resolve_params

    hard = resolve_params("smoke", world_sets("hard"))
    clean = resolve_params("default", world_sets("clean"))
    assert (hard["prepare"]["looks"], hard["prepare"]["photo"], hard["generate"]["hallucination_p"]) == \
        ("painted", "rendered", 0.3)
    assert (clean["prepare"]["looks"], clean["prepare"]["photo"], clean["generate"]["hallucination_p"]) == \
        ("generator", "flat", 0.0)
    for name in ("a.off", "b.off", "c.off"):
        (tmp_path / name).write_text("OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    cad = resolve_params("smoke", world_sets("cad", str(tmp_path)))
    assert cad["generate"]["hallucination_p"] == 0.3
    assert cad["prepare"]["train_shapes"] == f"{tmp_path / 'a.off'},{tmp_path / 'b.off'}"
    assert cad["prepare"]["test_shapes"] == str(tmp_path / "c.off")


def test_levers_runs_every_world_row_split_and_seed(cli, tmp_path):
    result = cli("bench", "levers", "--budget", "smoke", "--worlds", "hard,clean", "--splits", "validation,test",
                 "--seeds", "0", "--rows", "paper", "--out", tmp_path)
    assert result.exit_code == 0, result.output
    r = json.loads((tmp_path / "levers.json").read_text())
    cells = {(c["world"], c["split"]): c for c in r["cells"]}
    assert set(cells) == {(w, s) for w in ("hard", "clean") for s in ("validation", "test")}
    assert all(c["seeds"] == [0] and c["za_acc30_aligners"]["n"] == 1 and c["ub_acc30"]["n"] == 1
               for c in cells.values())
    assert not [run for run in r["runs"] if "error" in run]
    # two worlds, two sets of photos: the same seed's test images differ between them
    images = {w: sorted((tmp_path / "levers" / f"{w}-paper-test-s0" / "artifacts" / "prepare" / "images").iterdir())
              for w in ("hard", "clean")}
    assert [p.name for p in images["hard"]] == [p.name for p in images["clean"]]
    assert images["hard"][0].read_bytes() != images["clean"][0].read_bytes()
    md = (tmp_path / "levers.md").read_text()
    assert "| hard | paper | validation |" in md and "| clean | paper | test |" in md and " ± " in md
    assert _png(tmp_path / "levers.png")


def test_the_rows_before_more_photos_train_half_the_photos_with_twice_the_views():
    from pipeline.bench.budgets import BUDGETS
    from pipeline.bench.levers import ROWS

    run = BUDGETS["run"]
    by_name = {r.name: r for r in ROWS}
    assert by_name["paper"].size_sets(run) == ["prepare.num_train=12", "generate.num_views=84"]
    assert ROWS[-1].size_sets(run) == ["prepare.num_train=24", "generate.num_views=42"]  # the default preset's
    # the rows from "+ more photos, fewer views" on train on the budget's sizes, the rows before on half the photos
    assert [r.name for r in ROWS if not r.half_the_photos] == [r.name for r in ROWS[-3:]]
    assert ROWS[-3].name == "+ more photos, fewer views" and ROWS[-1].sets == ()
    from pipeline.params import resolve_params

    default = resolve_params("default")
    assert (default["prepare"]["num_train"], default["generate"]["num_views"]) == (run.num_train, run.num_views)
    big = BUDGETS["full"]
    assert by_name["paper"].size_sets(big) == [f"prepare.num_train={big.num_train // 2}", "generate.num_views=84"]


def test_levers_cells_are_the_mean_and_std_over_seeds():
    from pipeline.bench.levers import aggregate

    runs = [{"world": "hard", "row": "paper", "split": "test", "seed": s, "numbers": {"za_acc30_aligners": v}}
            for s, v in ((0, 0.2), (1, 0.4), (2, 0.9))]
    runs.append({"world": "hard", "row": "paper", "split": "test", "seed": 3, "error": "boom"})
    (cell,) = aggregate(runs, ("world", "row", "split"))
    assert cell["seeds"] == [0, 1, 2] and cell["za_acc30_aligners"]["n"] == 3
    assert cell["za_acc30_aligners"]["mean"] == pytest.approx(0.5)
    assert cell["za_acc30_aligners"]["std"] == pytest.approx(0.3605551, rel=1e-6)  # sample std (ddof 1)
