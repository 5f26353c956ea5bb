"""evgrasp experiment: plans, the folder rules, the report's tables and statistics, and a
smoke-scale ablation through the real command (interrupted and resumed)."""

from __future__ import annotations

import csv
import json
import signal
import subprocess
import time

import pytest
from conftest import EVGRASP, SHARED_DATA, assert_clean_error, run_cli

from evgrasp.errors import EvgraspError
from evgrasp.experiments import SCALES, build_plan, prepare_folder
from evgrasp.experiments import report as rep
from evgrasp.experiments.plan import ABLATION_MODELS, EXPERIMENTS


@pytest.mark.parametrize("name", list(EXPERIMENTS))
def test_every_plan_is_consistent(name):
    plan = build_plan(name, "smoke", seeds=2)
    ids = [s.id for s in plan.steps]
    assert len(ids) == len(set(ids))
    seen = set()
    for step in plan.steps:  # listed in an order that runs: every need comes before
        assert set(step.needs) <= seen, step.id
        seen.add(step.id)
        outputs = [s.output for s in plan.steps]
        assert outputs.count(step.output) == 1
    tests = [s for s in plan.steps if s.kind == "test"]
    fits = [s for s in plan.steps if s.kind == "fit"]
    if name == "grasp-nets":  # recording-wise only
        assert len(tests) == len(fits) and {s.row["protocol"] for s in tests} == {"recording"}
    else:
        assert len(tests) == 2 * len(fits)  # both protocols for every run
        assert {s.row["protocol"] for s in tests} == {"image", "recording"}
    assert {s.row["seed"] for s in tests} == {0, 1}


def test_the_ablation_plan_is_table_iii():
    plan = build_plan("ablation", "demo")
    fits = [s for s in plan.steps if s.kind == "fit"]
    assert {(s.row["model"], s.row["setting"]) for s in fits} == {
        (m, st) for m in ABLATION_MODELS for st in ("egrasp", "neuro", "neuro_transfer")}
    for step in fits:
        argv = list(step.argv)
        if step.row["setting"] == "neuro_transfer":  # from the same model's E-Grasp run
            assert argv[1:3] == ["--stage", "transfer"]
            source = argv[argv.index("--transfer.source") + 1]
            assert source == f"runs/{step.row['model']}/egrasp/seed0/checkpoints/best.ckpt"
            assert f"runs/{step.row['model']}/egrasp/seed0/fit" in step.needs
        frames = argv[argv.index("--data.frames") + 1]
        assert frames == ("data/egrasp.h5" if step.row["setting"] == "egrasp"
                          else "data/neuro.h5")
        assert argv[argv.index("--trainer.max_epochs") + 1] == str(
            SCALES["demo"].transfer_epochs if "transfer" in step.row["setting"]
            else SCALES["demo"].epochs)


def test_a_plan_does_not_depend_on_where_the_checkout_is():
    from evgrasp.experiments.plan import ROOT
    from evgrasp.experiments.runner import step_argv

    plan = build_plan("ablation", "smoke")
    text = json.dumps(plan.to_json())
    assert str(ROOT) not in text and '"configs/egrasp.yaml"' in text
    fit = next(s for s in plan.steps if s.kind == "fit")
    argv = step_argv(fit, ROOT)
    assert str(ROOT / "configs" / "egrasp.yaml") in argv  # resolved when the step runs
    assert (ROOT / "configs" / "model" / "m1.yaml").as_posix() in plan.commands()[5]


def test_repeats_defaults_to_the_papers_30_seeds():
    assert len(build_plan("repeats", "smoke").seeds) == 30
    assert len(build_plan("ablation", "smoke").seeds) == 1


@pytest.mark.parametrize("args, message", [
    (("nope", "demo", None), "unknown experiment 'nope'"),
    (("ablation", "huge", None), "unknown --scale 'huge'"),
    (("ablation", "demo", 0), "--seeds must be a positive integer"),
])
def test_bad_plans(args, message):
    with pytest.raises(EvgraspError, match=message):
        build_plan(*args)


def test_a_folder_of_another_plan_is_refused_or_moved_aside(tmp_path, capsys):
    folder = tmp_path / "exp"
    plan = build_plan("repeats", "smoke", seeds=2)
    prepare_folder(plan, folder)
    (folder / "result.txt").write_text("finished")
    prepare_folder(plan, folder)  # the same plan: carries on
    assert (folder / "result.txt").exists()
    other = build_plan("repeats", "smoke", seeds=3)
    with pytest.raises(EvgraspError, match="made by another plan .*seeds"):
        prepare_folder(other, folder)
    prepare_folder(other, folder, force=True)
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("exp.replaced-")]
    assert len(aside) == 1 and (aside[0] / "result.txt").read_text() == "finished"
    assert json.loads((folder / "plan.json").read_text())["seeds"] == [0, 1, 2]
    assert "moved the earlier" in capsys.readouterr().err
    stranger = tmp_path / "mine"
    stranger.mkdir()
    (stranger / "notes.txt").write_text("x")
    with pytest.raises(EvgraspError, match="holds no plan.json"):
        prepare_folder(plan, stranger)


# statistics and tables ---------------------------------------------------------------------

def test_summarise_and_the_spread_rule():
    s = rep.summarise([0.9, 0.8, 1.0])
    assert s["n"] == 3 and s["mean"] == pytest.approx(0.9) and s["std"] == pytest.approx(0.1)
    assert (s["min"], s["max"]) == (0.8, 1.0)
    assert rep.summarise([]) == {"n": 0}
    assert rep.summarise([0.5])["std"] == 0.0
    a, b = rep.summarise([0.90, 0.91, 0.92]), rep.summarise([0.80, 0.81, 0.82])
    assert rep.beyond_spread(a, b) is True  # 0.10 apart, std 0.01 each
    c = rep.summarise([0.85, 0.95, 0.75])
    assert rep.beyond_spread(a, c) is False  # 0.06 apart, std 0.10
    assert rep.beyond_spread(rep.summarise([0.9]), b) is None
    assert rep.cell(rep.summarise([0.9, 0.8, 1.0])) == "0.9000 ± 0.1000"
    assert rep.cell(rep.summarise([0.5])) == "0.5000" and rep.cell({"n": 0}) == "–"


def _rows():
    rows = []
    for seed, bump in ((0, 0.0), (1, 0.02)):
        for i, model in enumerate(ABLATION_MODELS):
            for setting in ("egrasp", "neuro", "neuro_transfer"):
                for protocol in ("image", "recording"):
                    v = 0.9 - 0.1 * i + bump - (0.2 if protocol == "recording" else 0)
                    rows.append({"model": model, "setting": setting, "protocol": protocol,
                                 "seed": seed, "parameters": 1000 * (i + 1),
                                 **{f"test/{m}": v for m in ("acc", "precision", "recall", "f1",
                                                             "miou")}})
    return rows


def test_table_iii_layout():
    lines = rep.table_iii(_rows(), "image", ABLATION_MODELS)
    assert lines[0] == ("| Dataset | Model | Accuracy | Precision | Recall | F1-Score | "
                        "Mean IoU |")
    body = lines[2:]
    assert len(body) == 15  # 3 settings x 5 models
    assert body[0].startswith("| E-Grasp | M-1 | 0.9100 ± 0.0141 (0.9947) |")
    assert body[1].startswith("|  | M-2 |")
    assert body[5].startswith("| Neuro-Grasp (No Transfer Learning) | M-1 |")
    assert body[10].startswith("| Neuro-Grasp (Transfer Learning) | M-1 |")
    assert body[14].endswith("(0.4391) |")  # M-5 with transfer, the paper's mean IoU
    recording = rep.table_iii(_rows(), "recording", ABLATION_MODELS)
    assert recording[2].startswith("| E-Grasp | M-1 | 0.7100 ± 0.0141")


def test_table_loss_layout():
    rows = [{"model": m, "loss": c, "setting": "egrasp", "protocol": "image", "seed": 0,
             "test/acc": 0.5, "test/miou": 0.25} for m in ("m1", "m2") for c in ("c1", "c2")]
    lines = rep.table_loss(rows, "image", "egrasp", rep.paper.TABLE_V)
    assert lines[0] == "| Model | C-1 Acc. | C-1 Mean IoU | C-2 Acc. | C-2 Mean IoU |"
    assert lines[2] == "| M-1 | 0.5000 (0.9942) | 0.2500 (0.9151) | 0.5000 (0.9956) | " \
                       "0.2500 (0.9118) |"


def test_spread_notes():
    rows = [r for r in _rows() if r["setting"] == "egrasp" and r["protocol"] == "image"]
    notes = rep.spread_notes(rows, ("model",), "test/acc")
    assert len(notes) == 4 and notes[0].startswith("- m1 ahead of m2 on test/acc: +0.1000")
    assert all("beyond the seed spread" in n for n in notes)
    one_seed = [r for r in rows if r["seed"] == 0]
    assert "spread unknown with one seed" in rep.spread_notes(one_seed, ("model",),
                                                              "test/acc")[0]


def test_grasp_nets_plan_and_table():
    from evgrasp.experiments.plan import GRASP_NETS
    from evgrasp.models.grasp import model_stride

    plan = build_plan("grasp-nets", "demo")
    fits = [s for s in plan.steps if s.kind == "fit"]
    assert [s.row["model"] for s in fits] == list(GRASP_NETS)
    for step in fits:
        argv = list(step.argv)
        size = int(argv[argv.index("--model.input_size") + 1])
        assert size >= SCALES["demo"].input_size and size % model_stride(step.row["model"]) == 0
        assert argv[argv.index("--data.split") + 1] == "recording"
    paper_fits = [s for s in build_plan("grasp-nets", "paper").steps if s.kind == "fit"]
    sizes = {s.row["model"]: s.argv[list(s.argv).index("--model.input_size") + 1]
             for s in paper_fits}
    assert sizes["grconvnet"] == "224" and sizes["aagdn"] == "320"
    rows = [{"model": m, "seed": seed, "parameters": 1000, "test/grasp_acc@0.25": 0.5 + seed / 10,
             "test/grasp_acc@0.30": 0.4, "test/grasp_acc@0.35": 0.3, "test/grasp_acc@0.40": 0.2}
            for m in ("grconvnet", "aagdn") for seed in (0, 1)]
    lines = rep.table_grasp_nets(rows)
    assert lines[0].startswith("| Model | Parameters | acc@0.25 | acc@0.30 |")
    assert lines[2] == "| GR-ConvNet | 1,000 | 0.5500 ± 0.0707 | 0.4000 ± 0.0000 | " \
                       "0.3000 ± 0.0000 | 0.2000 ± 0.0000 | 0.977 |"
    assert lines[3].startswith("| AAGDN |") and lines[3].endswith("| 0.993 |")


def test_results_csv(tmp_path):
    path = rep.write_results_csv(_rows(), tmp_path / "results.csv")
    with open(path, newline="") as f:
        got = list(csv.DictReader(f))
    assert len(got) == len(_rows())
    assert list(got[0])[:6] == ["model", "setting", "protocol", "seed", "parameters", "test/acc"]
    assert float(got[0]["test/acc"]) == pytest.approx(0.9)


# the command ------------------------------------------------------------------------------

def test_cli_errors_and_print_plan(tmp_path):
    assert_clean_error(run_cli("experiment", "nope"), "invalid choice")
    proc = run_cli("experiment", "repeats", "--scale", "smoke", "--seeds", "2", "--print-plan")
    assert proc.returncode == 0, proc.stderr
    lines = proc.stdout.splitlines()
    assert lines[0].startswith("evgrasp synth data/egrasp ")
    assert sum(line.startswith("evgrasp fit ") for line in lines) == 2
    assert sum(line.startswith("evgrasp test ") for line in lines) == 4


@pytest.mark.slow
@pytest.mark.timeout(1500)
def test_ablation_smoke_through_the_cli_interrupted_and_resumed(tmp_path):
    """`evgrasp experiment ablation --scale smoke`: stopped (SIGTERM) once the first run is
    trained, then run again: it finishes without retraining that run, and the report has every
    row of Table III under both protocols."""
    out = tmp_path / "ablation"
    cmd = [str(EVGRASP), "experiment", "ablation", "--scale", "smoke", "--out", str(out),
           "--jobs", "2"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    first = out / "runs" / "m1" / "egrasp" / "seed0" / "fit.done"
    deadline = time.monotonic() + 900
    while not first.exists() and proc.poll() is None and time.monotonic() < deadline:
        time.sleep(0.5)
    assert first.exists(), proc.communicate()[1]
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 143, err
    stamp = first.stat().st_mtime_ns
    plan = json.loads((out / "plan.json").read_text())
    again = subprocess.run(cmd, capture_output=True, text=True, timeout=1300)
    assert again.returncode == 0, again.stderr[-3000:]
    assert first.stat().st_mtime_ns == stamp  # not trained again
    assert "start runs/m1/egrasp/seed0/fit" not in again.stderr
    assert json.loads((out / "plan.json").read_text()) == plan
    report = (out / "report.md").read_text()
    for protocol in ("image-wise", "recording-wise"):
        assert f"## {protocol}" in report
    table = [line for line in report.splitlines() if line.startswith("| ") and "M-" in line]
    assert len(table) == 2 * 15  # 5 models x 3 settings, both protocols
    with open(out / "results.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert len(rows) == 30 and all(r["test/acc"] and r["parameters"] for r in rows)


# grasp-nets on Cornell ----------------------------------------------------------------------

def _cornell_folder(tmp_path):
    """A folder that passes for a Cornell dataset in a plan (a plan only checks it exists)."""
    folder = tmp_path / "Cornell"
    folder.mkdir()
    return folder


@pytest.mark.parametrize("with_objects", [False, True])
def test_grasp_nets_cornell_arm_is_five_folds_per_network_and_protocol(tmp_path, with_objects):
    from evgrasp.experiments.plan import CORNELL_FOLDS, GRASP_NETS

    folder = _cornell_folder(tmp_path)
    objects = tmp_path / "z.txt"
    objects.write_text("100 1 mug\n")
    plan = build_plan("grasp-nets", "demo", cornell=folder,
                      cornell_objects=objects if with_objects else None)
    assert plan.settings()["cornell"] == str(folder.resolve())
    imp = next(s for s in plan.steps if s.id == "data/cornell/import")
    assert imp.argv[:4] == ("import", "cornell", str(folder.resolve()), "data/cornell.h5")
    assert ("--objects" in imp.argv) == with_objects
    fits = [s for s in plan.steps if s.kind == "fit" and s.row["setting"].startswith("cornell")]
    protocols = ("image", "object") if with_objects else ("image",)
    assert {(s.row["model"], s.row["protocol"], s.row["fold"]) for s in fits} == {
        (m, p, k) for m in GRASP_NETS for p in protocols for k in range(CORNELL_FOLDS)}
    for step in fits:
        argv = list(step.argv)
        assert argv[argv.index("--data.split") + 1] == step.row["protocol"]
        assert argv[argv.index("--data.fold") + 1] == str(step.row["fold"])
        assert argv[argv.index("--trainer.max_epochs") + 1] == str(SCALES["demo"].cornell_epochs)
        assert "data/cornell/import" in step.needs
    tests = [s for s in plan.steps if s.kind == "test" and s.row["setting"].startswith("cornell")]
    assert len(tests) == len(fits)
    assert all("checkpoints/last.ckpt" in " ".join(s.argv) for s in tests)
    # a plan with Cornell is another plan than one without: never mixed in one folder
    prepare_folder(plan, tmp_path / "exp")
    with pytest.raises(EvgraspError, match="another"):
        prepare_folder(build_plan("grasp-nets", "demo"), tmp_path / "exp")


@pytest.mark.parametrize("kwargs, message", [
    ({"experiment": "ablation", "cornell": "."}, "belong to grasp-nets"),
    ({"experiment": "grasp-nets", "cornell_objects": "z.txt"}, "needs --cornell"),
    ({"experiment": "grasp-nets", "cornell": "no-such-folder"}, "not a folder"),
])
def test_cornell_options_are_checked(tmp_path, monkeypatch, kwargs, message):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(EvgraspError, match=message):
        build_plan(scale="smoke", **kwargs)
    proc = run_cli("experiment", kwargs["experiment"], "--scale", "smoke", "--print-plan",
                   *(["--cornell", kwargs["cornell"]] if "cornell" in kwargs else []),
                   *(["--cornell-objects", kwargs["cornell_objects"]]
                     if "cornell_objects" in kwargs else []), cwd=tmp_path)
    assert_clean_error(proc, message)


def test_cornell_table_is_the_mean_over_folds_with_the_papers_object_wise_figure():
    rows = [{"model": "aagdn", "setting": "cornell_object", "protocol": "object", "fold": k,
             "seed": 0, "parameters": 10, "test/grasp_acc@0.25": v, "test/grasp_acc@0.30": v,
             "test/grasp_acc@0.35": v, "test/grasp_acc@0.40": v}
            for k, v in enumerate((0.5, 0.7))]
    lines = rep.table_grasp_nets(rows, "object")
    assert lines[0].endswith("| paper: Cornell OW @0.25 |")
    assert lines[2] == ("| AAGDN | 10 | 0.6000 ± 0.1414 | 0.6000 ± 0.1414 | 0.6000 ± 0.1414 | "
                        "0.6000 ± 0.1414 | 0.988 |")


@pytest.mark.slow
def test_a_cornell_fold_of_the_plan_runs_and_is_reported(tmp_path):
    """The import, one network's fold (fit, test) of grasp-nets' Cornell arm through the real
    runner and commands, on the real sample; the report's Cornell section has its row."""
    from evgrasp.experiments import Plan, run_plan, write_report
    from evgrasp.experiments.report import collect

    sample = SHARED_DATA / "cornell"
    if not (sample / "pcd0100cpos.txt").is_file():
        pytest.skip(f"the Cornell sample is not in {SHARED_DATA}")
    full = build_plan("grasp-nets", "smoke", cornell=sample)
    keep = {"data/cornell/import", "runs/grconvnet/cornell_image/seed0/fold0/fit",
            "runs/grconvnet/cornell_image/seed0/fold0/test_image"}
    plan = Plan(full.experiment, full.scale, full.seeds,
                tuple(s for s in full.steps if s.id in keep), cornell=full.cornell)
    folder = tmp_path / "exp"
    prepare_folder(plan, folder)
    run_plan(plan, folder, say=lambda line: None)
    (row,) = collect(plan, folder)
    assert row["model"] == "grconvnet" and row["fold"] == 0 and row["parameters"] > 0
    assert 0.0 <= row["test/grasp_acc@0.25"] <= 1.0
    report = write_report(plan, folder).read_text()
    assert "## Cornell, image-wise (5-fold cross-validation)" in report
    assert "| GR-ConvNet |" in report.split("## Cornell, image-wise")[1]


@pytest.mark.parametrize(("jobs", "cores", "user", "threads"), [
    (1, 2, None, None),     # one run: PyTorch's own default (every core)
    (2, 2, None, "1"),
    (2, 16, None, "8"),
    (3, 2, None, "1"),      # never below one thread
    (2, 8, "3", "3"),       # what the user set is kept
])
def test_parallel_jobs_share_the_cores_out(jobs, cores, user, threads):
    from evgrasp.experiments.runner import THREAD_VARIABLES, job_environment

    environ = {"PATH": "/bin"} | ({"OMP_NUM_THREADS": user} if user else {})
    env = job_environment(jobs, cores=cores, environ=environ)
    assert env["PATH"] == "/bin"
    if threads is None:
        assert env == environ
    else:
        assert env["OMP_NUM_THREADS"] == threads
        assert all(env[name] == (threads if user is None else str(max(1, cores // jobs)))
                   for name in THREAD_VARIABLES if name != "OMP_NUM_THREADS")


def test_grasp_nets_tables_with_latency_and_the_angle_grid():
    rows = [{"model": "tdmagnet", "seed": 0, "parameters": 5, "test/grasp_acc@0.25": 0.6,
             "test/grasp_acc@0.30": 0.5, "test/grasp_acc@0.35": 0.4, "test/grasp_acc@0.40": 0.3,
             **{f"test/grasp_acc@0.25/{a}deg": a / 100 for a in (10, 15, 20, 25)}}]
    lines = rep.table_grasp_nets(rows, latency={"tdmagnet": {"median_ms": 104.4, "input": 224}})
    assert lines[0].endswith("| acc@0.40 | CPU ms, batch 1 (input) | paper: Cornell IW @0.25 |")
    assert lines[1].count("---") == 8
    assert lines[2] == ("| TDMAG-Net | 5 | 0.6000 | 0.5000 | 0.4000 | 0.3000 | 104 (224 x 224) | "
                        "0.989 |")
    assert rep.table_grasp_angles(rows)[2] == ("| TDMAG-Net | 0.1000 | 0.1500 | 0.2000 | "
                                               "0.2500 | 0.6000 |")


def test_latency_is_measured_once_per_folder(tmp_path):
    from evgrasp.experiments.latency import cached_latencies

    first = cached_latencies(tmp_path, ["ggcnn"])
    entry = first["ggcnn"]
    assert entry["input"] == 300 and 0 < entry["median_ms"] <= entry["p90_ms"]
    assert "AVX" in entry["machine"] or "cores" in entry["machine"]
    stamp = (tmp_path / "latency.json").stat().st_mtime_ns
    assert cached_latencies(tmp_path, ["ggcnn"]) == first  # read back, not measured again
    assert (tmp_path / "latency.json").stat().st_mtime_ns == stamp


def test_per_threshold_iou_curves_and_their_plot(tmp_path):
    rows = [{"model": m, "setting": "egrasp", "protocol": p, "seed": seed,
             **{f"test/jacc@{t}": base - float(t) + seed / 100
                for t in ("0.25", "0.30", "0.35", "0.40")}}
            for m, base in (("m1", 1.0), ("m5", 0.8)) for p in ("image", "recording")
            for seed in (0, 2)]
    rows.append({"model": "m2", "setting": "egrasp", "protocol": "image", "test/acc": 0.5})
    curves = rep.iou_curves(rows)
    assert set(curves) == {("egrasp", "image"), ("egrasp", "recording")}
    assert set(curves["egrasp", "image"]) == {"M-1", "M-5"}  # no Jaccard metrics: no curve
    assert curves["egrasp", "image"]["M-1"] == pytest.approx([0.76, 0.71, 0.66, 0.61])
    png = rep.plot_iou_thresholds(rows, tmp_path)
    assert png == tmp_path / "iou_thresholds.png"
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert rep.plot_iou_thresholds([{"model": "m1", "test/acc": 1.0}], tmp_path / "x") is None
