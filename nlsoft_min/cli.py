"""The nlsoft-min command line: collect data, train models, control the twin, serve the board.

Bad input (a missing or malformed file, an unknown model name, a bad value) ends with
one line on stderr naming the file or value and the problem, and exit status 2;
nothing already on disk is overwritten, since every file is written atomically and
only after its inputs were read and checked.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from nlsoft_min import data, deploy, experiments, footprint, golden, mpvm
from nlsoft_min.controller import MAX_HORIZON, ControllerConfig
from nlsoft_min.errors import InputError
from nlsoft_min.experiments import bench, plant_params, track
from nlsoft_min.files import (
    WEIGHTS_DIR,
    atomic_open,
    check_folder,
    check_writable,
    shipped_weights,
)
from nlsoft_min.model import (
    ARCHITECTURES,
    FLASH_LIMIT_BYTES,
    M_INPUTS,
    N_OUTPUTS,
    describe,
    load_model,
    model_from_dict,
    model_to_dict,
    save_model,
)
from nlsoft_min.plant import check_mass
from nlsoft_min.train import TrainConfig, check_data, evaluate, train

# `nlsoft-min train-all` collects this data set. With loads hung on and off (up to 150 g,
# beyond the paper's 137 g) every model tracked the nominal twin as well or better, and
# with 50 g hung on far better, than trained without (docs/results.md, "Robustness").
SHIPPED_DATA = {"repeats": 40, "seed": 1, "max_load_g": 150.0}
# Training seeds of the shipped weights. On the unloaded data set, GRUs trained with seeds
# 0 and 1 sent servo 1 into its slack range in the first Newton steps on the Eight and
# stayed stuck there; seed 2's tracked (docs/results.md). The seed was the only difference.
# The LSTM of seed 0 did not reject the 137 g load; seed 1's does (trained on the AMD EPYC
# host; on it seed 0's did not track at all, and seed 2's did not reject the load either).
SHIPPED_SEEDS = {"fc": 0, "gru": 2, "lstm": 1}
DEMO_DATA = {"repeats": 2, "seed": 2026}  # a fresh twin run, unseen in training
DEMO_RUN = {"weights": "gru", "path": "eight", "seconds": 20.0}  # `nlsoft-min demo`
TABLE_BEGIN, TABLE_END = "<!-- table1:begin -->", "<!-- table1:end -->"  # docs/results.md


class OneLineParser(argparse.ArgumentParser):
    """argparse with one error line (exit 2, no usage dump); the benchmarks' scripts
    use it too."""

    def error(self, message):
        sys.stderr.write(f"{self.prog}: error: {message}\n")
        sys.exit(2)

    def run(self, work) -> None:
        """Parse the command line and call ``work(args)``; an InputError from it ends the
        script with one line naming the script (exit status 1)."""
        args = self.parse_args()
        try:
            work(args)
        except InputError as e:
            raise SystemExit(f"{self.prog}: {e}") from None


def _log(line: str) -> None:
    print(line, file=sys.stderr, flush=True)


_json_stdout = sys.stdout  # where "--json -" writes; main() sends the summaries to stderr then


def _write_text(path: str, text: str) -> None:
    """Write ``text`` to ``path`` ("-" is stdout) through a temporary file."""
    if path == "-":
        _json_stdout.write(text)
        return
    with atomic_open(path) as f:
        f.write(text)


def _write_json(path: str | None, doc) -> None:
    if path:
        _write_text(path, json.dumps(doc, indent=2) + "\n")


def _check_writable(option: str, path: str) -> None:
    """InputError unless ``path`` names a file that can be written (files.check_writable)."""
    check_writable(f"{option} {path}", path)


def _check_out(option: str, path: str, suffixes) -> None:
    if Path(path).suffix.lower() not in suffixes:
        raise InputError(f"{option} {path}: output must end in {' or '.join(suffixes)}")
    _check_writable(option, path)


def _positive(name, value):
    if value < 1:
        raise InputError(f"{name} {value}: must be at least 1")


# Most repeats of the excitation a command simulates (the shipped data set has 40): each
# is 60 s of the twin and about 2 MB of memory (collect --repeats 10 peaked 15 MB above
# --repeats 1), before training makes its windows; 1e9 repeats grew memory for good.
MAX_REPEATS = 1000
# Most closed-loop runs a command makes per path: each is a run of the path on the twin
# (the Eight: 20 s of twin time, about 1 s here); 1e8 runs never ended.
MAX_RUNS = 1000


def _count(name, value, top, each):
    """InputError unless 1 <= value <= top; ``each`` says what one of them costs."""
    _positive(name, value)
    if value > top:
        raise InputError(f"{name} {value}: at most {top} (each is {each})")


def _runs(value):
    _count("--runs", value, MAX_RUNS, "a closed-loop run of the path on the twin")


def _repeats(value):
    _count("--repeats", value, MAX_REPEATS, "60 s of the twin, about 2 MB of data")


OUTPUT_FILES = ("json", "csv", "plot", "markdown")  # file options whose folder must exist


def _file_options(args):
    """(option, path) for every file a command reads or writes (not stdout's "-"); the
    files it reads when no option names them carry what they are instead of an option."""
    named = []
    for name in OUTPUT_FILES + ("out", "data", "weights", "path", "files"):
        value = getattr(args, name, None)
        for v in value if isinstance(value, list) else [value]:
            if not isinstance(v, (str, Path)) or str(v) in ("", "-"):
                continue
            if name == "path" and not str(v).lower().endswith(".csv"):
                continue  # a path's name (eight, ...), not a file (trajectories.make)
            option = "one of the golden files given" if name == "files" else f"--{name}"
            named.append((option, deploy.weights_path(str(v)) if name == "weights"
                          else Path(v)))
    func = getattr(args, "func", None)
    if func is cmd_train_all:  # the weights it writes (a model named twice: cmd_train_all)
        for model in dict.fromkeys(args.models or ARCHITECTURES):
            named.append(("--out-dir", Path(args.out_dir) / f"{model}.json"))
    reads = {cmd_table: ARCHITECTURES, cmd_footprint: ARCHITECTURES,  # shipped, by name
             cmd_demo: (DEMO_RUN["weights"],),
             cmd_bench: () if getattr(args, "weights", None) else ARCHITECTURES}
    named += [("one of the shipped weights it reads", shipped_weights(m))
              for m in reads.get(func, ())]
    if func is cmd_golden and args.action == "verify" and not args.files:
        named += [("one of the golden files it reads", f) for f in golden.recorded_files()]
    return named


def _check_distinct(args) -> None:
    """InputError if an output file is also another option's file: one would overwrite
    the other (a report over the weights just trained, over the data read)."""
    named = _file_options(args)
    for i, (option, path) in enumerate(named):
        if option.lstrip("-") not in OUTPUT_FILES + ("out", "out-dir"):
            continue
        for other, other_path in named[:i] + named[i + 1:]:
            if path.resolve() == other_path.resolve():
                also = f"given as {other}" if other.startswith("--") else other
                raise InputError(f"{option} {path}: also {also}; give each its own file")


def _check_common(args) -> None:
    """The options many commands share, checked before any work, so that a bad one never
    leaves a half-done job on disk (weights written, then the report refused)."""
    _check_distinct(args)
    for name in ("seed", "data_seed"):
        value = getattr(args, name, None)
        if value is not None and value < 0:
            raise InputError(f"--{name.replace('_', '-')} {value}: must be 0 or more")
    seconds = getattr(args, "seconds", None)
    if seconds is not None and not (np.isfinite(seconds) and seconds > 0):
        raise InputError(f"--seconds {seconds:g}: must be a positive number of seconds")
    for option, value in vars(args).items():  # '' would quietly mean "none" or "here"
        if value == "" or (isinstance(value, list) and "" in value):
            raise InputError(f"--{option.replace('_', '-')} '': an empty name")
    for name in OUTPUT_FILES:
        path = getattr(args, name, None)
        if path and path != "-":
            _check_writable(f"--{name}", path)


def _scored_seconds(seconds) -> None:
    """A run scored by its RMSE must outlast the ramp-in (experiments.rmse_mm)."""
    if seconds is not None and seconds <= experiments.RAMP_S:
        raise InputError(f"--seconds {seconds:g}: must be longer than the "
                         f"{experiments.RAMP_S:g} s ramp, after which the RMSE is scored")


# ------------------------------------------------------------------------ commands
def cmd_collect(args) -> int:
    _repeats(args.repeats)
    _check_out("--out", args.out, (".csv", ".npz"))
    t0 = time.time()
    check_mass("--max-load-g", args.max_load_g)
    dataset = data.collect(args.repeats, args.seed, log=_log, max_load_g=args.max_load_g)
    data.save(dataset, args.out)
    _log(f"collect: wrote {len(dataset)} samples ({len(dataset) * data.DT_S / 60:.1f} min "
         f"of twin time) to {args.out} in {time.time() - t0:.1f} s")
    return 0


def _train_config(args) -> TrainConfig:
    for name in ("epochs", "rollout_epochs", "folds"):
        _positive("--" + name.replace("_", "-"), getattr(args, name))
    for name in ("rollout_fresh_steps", "rollout_held_steps"):
        K = getattr(args, name)
        if K < 0 or K == 1:  # one step is stage 1's loss
            raise InputError(f"--{name.replace('_', '-')} {K}: must be 0 (off) or at least 2 "
                             "(one step is the teacher-forced loss)")
    return TrainConfig(epochs=args.epochs, rollout_fresh_steps=args.rollout_fresh_steps,
                       rollout_held_steps=args.rollout_held_steps,
                       rollout_epochs=args.rollout_epochs,
                       seed=TrainConfig.seed if args.seed is None else args.seed)


def _train_one(name, dataset, args, cfg, provenance, out) -> dict:
    t0 = time.time()
    try:
        model, report = train(name, dataset, args.folds, cfg, log=_log)
    except InputError as e:  # too little data for the folds or rollouts: name the data
        raise InputError(f"{provenance['data'].get('file', 'the collected data')}: {e}") from None
    report["train_seconds"] = round(time.time() - t0, 1)
    try:  # what a weights file may hold (finite, float32's range), checked before writing one
        model_from_dict(model_to_dict(model), "the trained model")
    except InputError as e:
        raise InputError(f"{provenance['data'].get('file', 'the collected data')}: training "
                         f"diverged ({e}); check the data's units and range") from None
    model.provenance = {**provenance, "command": " ".join(["nlsoft-min"] + sys.argv[1:]),
                        **{k: report[k] for k in ("folds", "l2_mm", "rollout_l2_mm",
                                                  "free_run_l2_mm", "config")}}
    save_model(model, out)
    _log(f"{describe(model)}: {args.folds}-fold L2 {report['l2_mm']['mean']:.3f} +/- "
         f"{report['l2_mm']['std']:.3f} mm; wrote {out} ({report['train_seconds']} s)")
    return report


def cmd_train(args) -> int:
    if args.model not in ARCHITECTURES:
        raise InputError(f"--model {args.model!r}: unknown model, choose one of "
                         f"{', '.join(ARCHITECTURES)}")
    _check_out("--out", args.out, (".json",))
    cfg = _train_config(args)  # checked before the data are read
    dataset = data.load(args.data)
    provenance = {"data": {"file": str(args.data), "samples": len(dataset)}}
    report = _train_one(args.model, dataset, args, cfg, provenance, args.out)
    _write_json(args.json, report)
    return 0


def cmd_train_all(args) -> int:
    out_dir = check_folder(f"--out-dir {args.out_dir}", args.out_dir)
    cfg = _train_config(args)
    _repeats(args.repeats)
    names = args.models or list(ARCHITECTURES)
    for name in names:
        if name not in ARCHITECTURES:
            raise InputError(f"--models {name!r}: choose from {', '.join(ARCHITECTURES)}")
    _once("--models", names)
    check_mass("--max-load-g", args.max_load_g)
    planned = data.layout(args.repeats, args.data_seed)
    for name in names:  # every model's folds checked before the twin runs
        try:
            check_data(name, planned, args.folds, cfg)
        except InputError as e:
            raise InputError(f"the data to collect ({name}): {e}") from None
    dataset = data.collect(args.repeats, args.data_seed, log=_log, max_load_g=args.max_load_g)
    provenance = {"data": {"source": "twin", "repeats": args.repeats, "seed": args.data_seed,
                           "max_load_g": args.max_load_g, "samples": len(dataset),
                           "command": f"nlsoft-min collect --repeats {args.repeats} "
                                      f"--seed {args.data_seed} "
                                      f"--max-load-g {args.max_load_g:g}"}}
    reports = {}
    for name in names:
        seed = SHIPPED_SEEDS[name] if args.seed is None else args.seed
        reports[name] = _train_one(name, dataset, args, replace(cfg, seed=seed), provenance,
                                   out_dir / f"{name}.json")
    _write_json(args.json, reports)
    print(results_table(reports))
    return 0


def results_table(reports) -> str:
    """Markdown table of train reports, for docs/results.md."""
    def cell(stats):
        return f"{stats['mean']:.3f} ± {stats['std']:.3f}"

    lines = ["| model | n_d | d_d | params | float32 bytes | L2 one step [mm] | "
             "L2 10-step rollout [mm] | L2 free run [mm] | same, before rollout training | "
             "train time [s] |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for name, r in reports.items():
        tf = r.get("teacher_forced")
        before = (f"{cell(tf['l2_mm'])} / {cell(tf['rollout_l2_mm'])} / "
                  f"{cell(tf['free_run_l2_mm'])}") if tf else "–"
        lines.append(f"| {name} | {r['n_d']} | {r['d_d']} | {r['n_params']} | "
                     f"{r['flash_bytes']} | {cell(r['l2_mm'])} | {cell(r['rollout_l2_mm'])} | "
                     f"{cell(r['free_run_l2_mm'])} | {before} | {r.get('train_seconds', '')} |")
    first = next(iter(reports.values()))
    lines.append(f"| hold y_t (baseline) | | | | | {cell(first['hold_l2_mm'])} | "
                 f"{cell(first['hold_rollout_l2_mm'])} | | | |")
    return "\n".join(lines)


def _once(option, values) -> None:
    """InputError if a value is given twice (the same file would run twice)."""
    repeated = [v for i, v in enumerate(map(str, values)) if v in map(str, values[:i])]
    if repeated:
        raise InputError(f"{option} {repeated[0]}: given twice")


def _load_models(paths) -> list:
    """[(path as given, model)] for ``--weights``, every file validated."""
    _once("--weights", paths)
    return [(str(p), _load_weights(p)) for p in paths]


def _evaluate_models(models, dataset, source) -> dict:
    """{label: errors} per (path, model); the label is the model's architecture, or the
    file as given when two files hold the same architecture (your GRU beside ours)."""
    archs = [model.architecture for _, model in models]
    results = {}
    for path, model in models:
        try:
            res = evaluate(model, dataset)
        except InputError as e:
            raise InputError(f"{source}: {e}") from None
        res.update({"weights": path, "n_params": model.n_params,
                    "flash_bytes": model.flash_bytes,
                    "fits_flash": model.flash_bytes <= FLASH_LIMIT_BYTES})
        results[model.architecture if archs.count(model.architecture) == 1 else path] = res
    return results


def _print_evaluation(results, title) -> None:
    def mm(r, key, width):  # "-" where the data hold no rollout window
        return f"{r[key]:{width}.3f}" if key in r else f"{'-':>{width}}"

    width = max([8] + [len(name) + 2 for name in results])  # labels may be file names
    print(f"{title}; L2 errors in mm")
    print(f"{'model':{width}}{'params':>6}{'bytes':>7}{'one step':>10}{'10-step rollout':>17}"
          f"{'free run':>10}")
    for name, r in results.items():
        print(f"{name:{width}}{r['n_params']:6d}{r['flash_bytes']:7d}{r['l2_mm']:10.3f}"
              f"{mm(r, 'rollout_l2_mm', 17)}{r['free_run_l2_mm']:10.3f}")
    first = next(iter(results.values()))
    print(f"{'hold y_t':{width + 13}}{first['hold_l2_mm']:10.3f}"
          f"{mm(first, 'hold_rollout_l2_mm', 17)}{'-':>10}")


def cmd_evaluate(args) -> int:
    models = _load_models(args.weights)  # before the data: fresh twin data take a while
    if args.data:
        dataset = data.load(args.data)
        title = f"{args.data}: {len(dataset)} samples"
    else:
        _repeats(args.repeats)
        dataset = data.collect(args.repeats, args.seed, log=_log)
        title = f"fresh twin data: {args.repeats} repeats, seed {args.seed}"
    results = _evaluate_models(models, dataset, args.data or "the fresh twin data")
    _print_evaluation(results, title)
    _write_json(args.json, results)
    return 0


def cmd_track(args) -> int:
    _runs(args.runs)
    _scored_seconds(args.seconds)
    model = _controller_weights(args.weights)
    params = plant_params(args.plant)
    config = _config(args)
    result = track(model, args.path, args.runs, args.seed, params, config, args.seconds,
                   log=_log)
    r = result["rmse_mm"]
    print(f"{args.path}: RMSE {r['mean']:.3f} +/- {r['std']:.3f} mm over {args.runs} run(s); "
          f"step {result['step_ms']['median']:.3f} ms median, {result['step_ms']['p99']:.3f} ms "
          f"p99; faults {result['faults']}")
    _write_json(args.json, result)
    return 0


def cmd_bench(args) -> int:
    _positive("--steps", args.steps)
    _horizon(args.horizon)
    paths = args.weights or [shipped_weights(name) for name in ARCHITECTURES]
    _once("--weights", paths)
    models = [_controller_weights(p) for p in paths]  # validate every file first
    rows = [bench(m, args.horizon, args.steps, args.seed, log=_log) for m in models]
    print(f"median times [ms] on this host, N = {args.horizon}, {args.steps} calls each")
    print(f"{'model':6}{'predict':>9}{'d1 sten':>9}{'d1 bp':>8}{'d1+d2':>8}{'shared':>8}  "
          + "  ".join(f"step {m}" for m in rows[0]["step_ms"]))
    for r in rows:
        print(f"{r['model']:6}{r['prediction_ms']:9.3f}{r['first_derivative_ms']:9.3f}"
              f"{r['first_derivative_backprop_ms']:8.3f}{r['first_and_second_ms']:8.3f}"
              f"{r['both_shared_ms']:8.3f}  "
              + "  ".join(f"{v:{len('step ' + m)}.3f}" for m, v in r["step_ms"].items()))
    _write_json(args.json, {"rows": rows})
    return 0


def _load_weights(value):
    """The model in weights file ``value``, or the shipped one named fc, gru or lstm
    (deploy.weights_file, as hil and deploy take them)."""
    return load_model(deploy.weights_file(str(value)))


def _controller_weights(value):
    """``_load_weights`` for a command that closes the loop: InputError naming the file
    if the controller cannot run its model."""
    model = _load_weights(value)
    if model.carry_state:
        raise InputError(f"{deploy.weights_file(str(value))}: a carry_state model; the "
                         "controller does not support those yet")
    return model


def _shipped(name) -> Path:
    p = shipped_weights(name)
    if not p.exists():
        raise InputError(f"{p}: shipped weights missing (run `nlsoft-min train-all`)")
    return p


def _horizon(N) -> None:
    _positive("--horizon", N)
    if N > MAX_HORIZON:
        raise InputError(f"--horizon {N}: at most {MAX_HORIZON} (8.3 s at 120 Hz)")


def _config(args, Q=ControllerConfig.Q, Lam=ControllerConfig.Lam) -> ControllerConfig:
    """The controller's settings from --horizon, --mode, --Q and --Lam (defaults ``Q``,
    ``Lam``)."""
    _horizon(args.horizon)
    return ControllerConfig(N=args.horizon, mode=args.mode,
                            Q=_weights("--Q", args.Q, N_OUTPUTS, Q),
                            Lam=_weights("--Lam", args.Lam, M_INPUTS, Lam))


def _csv(values) -> str:
    return ",".join(f"{v:g}" for v in values)


def _weights(option, text, size, default):
    """Diagonal weights from ``option``'s comma-separated text, else ``default``."""
    if text is None:
        return default
    try:
        return tuple(float(v) for v in text.split(","))
    except ValueError:
        raise InputError(f"{option} {text!r}: need {size} numbers separated by commas") from None


def table_markdown(doc) -> str:
    """Table 1 as Markdown: the twin's RMSE beside the paper's, for docs/results.md."""
    lines = [f"| model | params | {' | '.join(p.capitalize() for p in experiments.PATHS)} |",
             "|---|---|" + "---|" * len(experiments.PATHS)]
    for row in doc["rows"]:
        paper = experiments.PAPER_TABLE1.get(row["model"], {})
        cells = []
        for path in experiments.PATHS:
            r = row[path]
            cell = f"{r['mean']:.2f} ± {r['std']:.2f}"
            if path in paper:
                cell += f" (paper {paper[path][0]:.2f} ± {paper[path][1]:.2f})"
            cells.append(cell)
        n_paper = f" (paper {paper['n_params']})" if paper else ""
        lines.append(f"| {row['model']} | {row['n_params']}{n_paper} | {' | '.join(cells)} |")
    return "\n".join(lines) + "\n"


def _read_block_file(path: str) -> str:
    """The Markdown file ``path``, checked to hold the Table 1 markers once each."""
    try:
        text = Path(path).read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read ({getattr(e, 'strerror', None) or e})") from None
    if (text.count(TABLE_BEGIN) != 1 or text.count(TABLE_END) != 1
            or text.index(TABLE_END) < text.index(TABLE_BEGIN)):
        raise InputError(f"{path}: needs one {TABLE_BEGIN} line and, after it, one "
                         f"{TABLE_END} line")
    return text


def _replace_block(path: str, block: str) -> None:
    """Put ``block`` between the Table 1 markers of the Markdown file ``path``."""
    text = _read_block_file(path)
    head, rest = text.split(TABLE_BEGIN)
    _, tail = rest.split(TABLE_END)
    _write_text(path, f"{head}{TABLE_BEGIN}\n{block}{TABLE_END}{tail}")


def cmd_table(args) -> int:
    _runs(args.runs)
    _scored_seconds(args.seconds)
    if args.markdown:
        _read_block_file(args.markdown)  # before the long run, not after it
    models = {name: load_model(_shipped(name)) for name in ARCHITECTURES}
    doc = experiments.table(models, args.runs, args.seed, _config(args), args.seconds, _log)
    block = table_markdown(doc)
    print(f"Table 1 on the twin: RMSE [mm], mean ± std over {args.runs} run(s)")
    print(block, end="")
    if args.markdown:
        _replace_block(args.markdown, block)
    _write_json(args.json, doc)
    return 0


def cmd_robust(args) -> int:
    _runs(args.runs)
    _scored_seconds(args.seconds)
    model = _controller_weights(args.weights)
    doc = experiments.robustness(model, args.path, args.runs, args.seed, _config(args),
                                 args.seconds, log=_log)
    n = doc["nominal"]
    print(f"{args.path}: nominal RMSE {n['mean']:.3f} +/- {n['std']:.3f} mm")
    for v in doc["variants"]:
        print(f"  {v['plant']:22} RMSE {v['rmse_mm']['mean']:.3f} +/- {v['rmse_mm']['std']:.3f}"
              f" mm  ({v['ratio']:.2f} x nominal)")
    _write_json(args.json, doc)
    return 0


def cmd_disturb(args) -> int:
    if args.plot:  # before the run: a bad name, or no matplotlib, fails in one line first
        from nlsoft_min import figures
        _check_out("--plot", args.plot, (".png",))
        figures.pyplot()
    check_mass("--load-g", args.load_g)  # named as typed (disturb checks it as load_g)
    model = _controller_weights(args.weights)
    config = _config(args, experiments.DISTURB_Q, experiments.DISTURB_LAM)
    doc = experiments.disturb(model, args.seed, config, args.load_g, path=args.path)
    if args.plot:
        figures.disturbance(doc, args.plot)
    del doc["runs"]  # the trajectories stay out of the JSON
    d, e = doc["y2_deviation_mm"], doc["y2_deviation_em_mm"]
    print(f"+{args.load_g:g} g over {doc['load_window_s'][0]:g}-{doc['load_window_s'][1]:g} s: "
          f"y2 deviation {d['closed']:.3f} mm closed loop, {d['open']:.3f} mm open loop, "
          f"rejection_ratio {_ratio(doc['rejection_ratio'])}; u0 changed by "
          f"{doc['u0_change_rad']:+.3f} rad")
    c = doc["y2_change_mm"]
    held = "the point is held" if args.path == "point" else f"the path {args.path} is tracked"
    print(f"  y2 changed by {c['closed']:+.3f} mm closed loop ({c['open']:+.3f} open loop), "
          f"its estimate by {c['estimate']:+.3f} mm; without the disturbances {held} to "
          f"{doc['undisturbed_rmse_mm']:.3f} mm RMSE")
    w = doc["y2_ripple_mm"]
    print(f"  ripple of y2 while loaded {w['closed']:.3f} mm closed loop (strongest at "
          f"{w['closed_peak_hz']:.1f} Hz), {w['open']:.3f} open loop, {w['undisturbed']:.3f} "
          "undisturbed")
    print(f"EM interference over {doc['em_window_s'][0]:g}-{doc['em_window_s'][1]:g} s: y2 "
          f"deviation {e['closed']:.3f} mm closed loop, {e['open']:.3f} mm open loop; mean "
          f"sensor change {doc['sensor_change']['em']:.3f}")
    _write_json(args.json, doc)
    return 0


FIGURE_FILES = ("hysteresis.png", "predictions.png", "tracking_eight.png", "disturbance.png")


def _json_not_onto(json_path, targets, who) -> None:
    """InputError if --json names one of the files ``who`` writes: checked before any work."""
    for target in targets:
        if json_path and json_path != "-" and Path(json_path).resolve() == target.resolve():
            raise InputError(f"--json {json_path}: {who} writes {target} there")


def cmd_figures(args) -> int:
    from nlsoft_min import figures
    out = check_folder(f"--out {args.out}", args.out)
    _json_not_onto(args.json, [out / name for name in FIGURE_FILES], "the command")
    figures.pyplot()  # fail early, with one line, when matplotlib is missing
    gru = load_model(_shipped("gru"))
    loop, predictions, tracking, disturbance = (out / name for name in FIGURE_FILES)
    written = [figures.hysteresis_loop(loop, args.seed)]
    _log("figures: model predictions on fresh twin data ...")
    dataset = data.collect(1, DEMO_DATA["seed"])
    written.append(figures.predictions(gru, dataset, predictions))
    _log("figures: tracking the eight ...")
    run = experiments.run_path(gru, "eight", args.seed, None, None, 20.0)
    written.append(figures.tracking_3d(run, tracking, "GRU, eight"))
    _log("figures: the disturbance experiment ...")
    written.append(figures.disturbance(experiments.disturb(gru, args.seed), disturbance))
    for p in written:
        print(p)
    _write_json(args.json, {"seed": args.seed, "figures": [str(p) for p in written]})
    return 0


def _ratio(value) -> str:
    return "n/a (no load)" if value is None else f"{value:.3f}"


def cmd_demo(args) -> int:
    out = check_folder(f"--out {args.out}", args.out)
    csv_path, png_path = (out / f"demo_{DEMO_RUN['path']}{ext}" for ext in (".csv", ".png"))
    for target in (csv_path, png_path):  # before the run, so a bad target costs nothing
        _check_writable("--out", str(target))
    _json_not_onto(args.json, [csv_path, png_path], "the demo")
    from nlsoft_min import figures
    try:
        figures.pyplot()
        no_plot = None
    except InputError as e:  # matplotlib is an optional extra: the demo goes on without
        no_plot = str(e)
    model = load_model(_shipped(DEMO_RUN["weights"]))
    _log(f"demo: {DEMO_RUN['weights'].upper()} tracks the {DEMO_RUN['path']} on the twin for "
         f"{DEMO_RUN['seconds']:g} s ...")
    run = experiments.run_path(model, DEMO_RUN["path"], args.seed, None, None,
                               DEMO_RUN["seconds"])
    rmse = experiments.rmse_mm(run)
    step_ms = 1e3 * float(np.median(run["step_s"]))
    print(f"{DEMO_RUN['path']}: RMSE {rmse:.2f} mm (true position against the reference, "
          f"after the {experiments.RAMP_S:g} s ramp); control step {step_ms:.2f} ms median, "
          f"{1e3 / step_ms:.0f} Hz possible, {1 / run['dt_s']:.0f} Hz used; faults "
          f"{run['faults']}")
    _write_text(str(csv_path), run_csv(run))
    print(f"trajectory: {csv_path}")
    if no_plot is None:
        png = figures.tracking_3d(run, png_path,
                                  f"{DEMO_RUN['weights'].upper()}, {DEMO_RUN['path']}")
        print(f"3-D plot: {png}")
    else:
        print(f"no plot: {no_plot}")
    _write_json(args.json, {"path": DEMO_RUN["path"], "weights": DEMO_RUN["weights"],
                            "seconds": DEMO_RUN["seconds"], "rmse_mm": rmse,
                            "step_ms_median": step_ms, "faults": run["faults"],
                            "csv": str(csv_path)})
    return 0


def cmd_golden(args) -> int:
    if args.action == "record":
        if args.files:
            raise InputError(f"golden record {' '.join(args.files)}: record takes no files "
                             "(it writes every episode into --out-dir)")
        for path in golden.record(args.out_dir, log=_log):
            _log(f"wrote {path}")
        return 0
    if args.steps is not None:
        _positive("--steps", args.steps)
    report = golden.verify(args.files or None, args.steps, tuple(args.runtimes), log=_log)
    _write_json(args.json, report)
    keys = ("files", "max_abs_du_rad", "step_max_abs_du_rad", "float32_step_max_abs_du_rad",
            "float32_free_max_abs_du_rad", "passed")
    print(json.dumps({k: report[k] for k in keys if k in report}))
    if not report["passed"]:
        why = f"; {report['errors'][0]}" if report["errors"] else ""  # the first, in a line
        sys.stderr.write(f"nlsoft-min: golden verify failed: worst |du| "
                         f"{report['max_abs_du_rad']} rad, float32 per step "
                         f"{report.get('float32_step_max_abs_du_rad')} rad, missing "
                         f"{report['missing']}{why}\n")
        return 1
    return 0


def cmd_install_micropython(args) -> int:
    mpvm.install()
    print(mpvm.run("import sys; print(sys.implementation.name, sys.version)").strip())
    return 0


def run_csv(run) -> str:
    """A run as CSV: t [s], reference, true and estimated position [mm], commands [rad]."""
    cols = ["t", "ref_y0", "ref_y1", "ref_y2", "y0", "y1", "y2", "yhat_y0", "yhat_y1",
            "yhat_y2", "u0", "u1"]
    T = len(run["u_rad"])
    table = np.column_stack([(1 + np.arange(T)) * run["dt_s"], run["reference_mm"],
                             run["position_mm"], run["y_hat_mm"], run["u_rad"]])
    # Commands at full precision (repr), so a replay sends exactly what was sent; the
    # rest to 6 significant digits (micrometres, microseconds).
    body = "\n".join(",".join([f"{v:.6g}" for v in row[:-2]] + [repr(float(v)) for v in row[-2:]])
                     for row in table)
    return ",".join(cols) + "\n" + body + "\n"


def cmd_deploy(args) -> int:
    plan = deploy.plan(args.port, args.weights, args.path, args.neutral_mm, args.u0_deg,
                       args.seconds, args.mpy, args.stage)
    deploy.execute(plan, args.dry_run)
    if not args.dry_run:
        print(f"deployed: reset the board to start it (mpremote connect {args.port} reset)")
    return 0


def cmd_footprint(args) -> int:
    footprint.check_settings(args.steps, args.warmup, args.host_steps, args.jobs)
    if args.json and args.json != "-":
        _check_out("--json", args.json, (".json",))
    doc = footprint.measure(args.steps, args.warmup, args.host_steps, args.jobs, log=_log)
    print(footprint.table(doc))
    _write_json(args.json, doc)
    return 0


HIL_MIN_FRESH = 0.5  # share of samples with a fresh command below which hil fails


def cmd_hil(args) -> int:
    from nlsoft_min import hil  # POSIX ptys (tty): imported by the commands that use them

    if (args.port is None) == (not args.simulate_device):
        raise InputError("hil: give --port PORT or --simulate-device (one of them)")
    if args.Q is not None or args.Lam is not None:
        # START carries N and the mode only: the board would run its default Q and Lambda
        raise InputError("hil: --Q and --Lam cannot reach the board (START sends --horizon "
                         "and --mode only)")
    _scored_seconds(args.seconds)
    if args.csv == "-" and args.json == "-":
        raise InputError("--csv - and --json -: only one of them can go to standard output")
    for option, path, suffixes in (("--csv", args.csv, (".csv",)),
                                   ("--json", args.json, (".json",))):
        if path and path != "-":
            _check_out(option, path, suffixes)
    weights = deploy.weights_file(args.weights)  # fc, gru, lstm or a file, as for deploy
    doc, result = hil.hil(args.port, args.simulate_device, weights, args.path,
                          args.seconds, args.seed, _config(args), args.rate, log=_log)
    if args.csv:
        _write_text(args.csv, run_csv(result))
    print(json.dumps(doc))
    _write_json(args.json, doc)
    return _hil_verdict(doc)


def _hil_verdict(doc) -> int:
    """0 for a run the board served; 1, with one line on stderr, when it sent a fresh
    command for under HIL_MIN_FRESH of the samples or did not acknowledge the final STOP
    (it had stopped on its own: a fault, or weights its float32 cannot run)."""
    fresh, steps = doc["fresh_commands"], doc["steps"]
    if fresh >= HIL_MIN_FRESH * steps and doc["stop_acked"]:
        return 0
    reasons = " ".join("; ".join(doc["link"]["stop_reasons"]).split()) or "none given"
    print(f"nlsoft-min: error: hil: the board sent a fresh command for {fresh} of {steps} samples"
          f"{'' if doc['stop_acked'] else ' and did not acknowledge the final STOP'} "
          f"(its stop reasons: {reasons}): not a run to trust", file=sys.stderr)
    return 1


def cmd_log(args) -> int:
    from nlsoft_min import hil  # as in cmd_hil

    _check_out("--out", args.out, (".csv", ".npz"))
    doc = hil.record(args.port, args.out, args.seconds, log=_log)
    print(json.dumps(doc))
    return 0


# ------------------------------------------------------------------------ parser
def build_parser() -> argparse.ArgumentParser:
    parser = OneLineParser(prog="nlsoft-min", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)

    p = sub.add_parser("collect", help="run the three-stage excitation on the twin and log it")
    p.add_argument("--repeats", type=int, default=SHIPPED_DATA["repeats"])
    p.add_argument("--seed", type=int, default=SHIPPED_DATA["seed"])
    p.add_argument("--max-load-g", type=float, default=SHIPPED_DATA["max_load_g"],
                   help="hang loads of up to this mass [g] on and off at random (0: none)")
    p.add_argument("--out", required=True, help="FILE.csv or FILE.npz")
    p.set_defaults(func=cmd_collect)

    def train_options(q):
        q.add_argument("--folds", type=int, default=10)
        q.add_argument("--epochs", type=int, default=TrainConfig.epochs)
        q.add_argument("--rollout-fresh-steps", type=int,
                       default=TrainConfig.rollout_fresh_steps,
                       help="K of the fine-tuning rollouts with sensors read afresh "
                       "(0: off, else at least 2)")
        q.add_argument("--rollout-held-steps", type=int, default=TrainConfig.rollout_held_steps,
                       help="K of the fine-tuning rollouts with sensors held "
                       "(0: off, else at least 2)")
        q.add_argument("--rollout-epochs", type=int, default=TrainConfig.rollout_epochs)
        q.add_argument("--seed", type=int, default=None,
                       help="initialisation and shuffling seed (train: 0; train-all: "
                            f"{SHIPPED_SEEDS} unless given)")
        q.add_argument("--json", help="write the report as JSON here ('-': stdout)")

    p = sub.add_parser("train", help="train one model on a CSV/NPZ log (10-fold report)")
    p.add_argument("--model", required=True, help="fc, gru or lstm")
    p.add_argument("--data", required=True)
    p.add_argument("--out", required=True, help="weights file to write (.json)")
    train_options(p)
    p.set_defaults(func=cmd_train)

    p = sub.add_parser("train-all", help="collect the shipped data set and train fc, gru, lstm")
    p.add_argument("--repeats", type=int, default=SHIPPED_DATA["repeats"])
    p.add_argument("--data-seed", type=int, default=SHIPPED_DATA["seed"])
    p.add_argument("--max-load-g", type=float, default=SHIPPED_DATA["max_load_g"],
                   help="hang loads of up to this mass [g] on and off at random (0: none)")
    p.add_argument("--models", nargs="+", help="only these of fc, gru, lstm (default: all)")
    p.add_argument("--out-dir", default=str(WEIGHTS_DIR))
    train_options(p)
    p.set_defaults(func=cmd_train_all)

    p = sub.add_parser("evaluate", help="L2 errors of weights files on a log or fresh twin data")
    p.add_argument("--weights", nargs="+", required=True, help="fc, gru, lstm or FILE.json")
    p.add_argument("--data", help="CSV/NPZ log (default: collect fresh twin data)")
    p.add_argument("--repeats", type=int, default=DEMO_DATA["repeats"])
    p.add_argument("--seed", type=int, default=DEMO_DATA["seed"])
    p.add_argument("--json")
    p.set_defaults(func=cmd_evaluate)

    def controller_options(q):
        q.add_argument("--horizon", type=int, default=ControllerConfig.N, help="N")
        q.add_argument("--mode", default=ControllerConfig.mode, help="derivative mode")
        q.add_argument("--Q", metavar="Q0,Q1,Q2", help="output weights [1/mm^2] (default: "
                       f"{_csv(ControllerConfig.Q)}; disturb: {_csv(experiments.DISTURB_Q)})")
        q.add_argument("--Lam", metavar="L0,L1", help="input-rate weights [1/rad^2] (default: "
                       f"{_csv(ControllerConfig.Lam)}; disturb: {_csv(experiments.DISTURB_LAM)})")
        q.add_argument("--seed", type=int, default=0)
        q.add_argument("--json")

    p = sub.add_parser("track", help="closed loop on the twin: RMSE against a reference path")
    p.add_argument("--weights", default="gru", help="fc, gru, lstm or FILE.json")
    p.add_argument("--path", default="eight", help="eight, pringle, line or FILE.csv")
    p.add_argument("--runs", type=int, default=1)
    p.add_argument("--seconds", type=float, default=None, help="path length (default: its own)")
    p.add_argument("--plant", action="append", default=[], metavar="KEY=VALUE",
                   help="twin parameter, e.g. load_g=50 (repeatable)")
    controller_options(p)
    p.set_defaults(func=cmd_track)

    p = sub.add_parser("bench", help="time prediction, derivatives and the control step")
    p.add_argument("--weights", nargs="+",
                   help="fc, gru, lstm or FILE.json (default: the shipped three)")
    p.add_argument("--horizon", type=int, default=3, help="N (the paper timed N = 3)")
    p.add_argument("--steps", type=int, default=5000, help="calls per median")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    p.set_defaults(func=cmd_bench)

    p = sub.add_parser("table", help="the paper's Table 1 on the twin: every model, every path")
    p.add_argument("--runs", type=int, default=10)
    p.add_argument("--seconds", type=float, default=None, help="path length (default: its own)")
    p.add_argument("--markdown", help="update the Table 1 block of this Markdown file")
    controller_options(p)
    p.set_defaults(func=cmd_table)

    p = sub.add_parser("robust", help="RMSE on a stiffer, softer, loaded and noisier twin")
    p.add_argument("--weights", default="gru", help="fc, gru, lstm or FILE.json")
    p.add_argument("--path", default="eight")
    p.add_argument("--runs", type=int, default=3)
    p.add_argument("--seconds", type=float, default=None)
    controller_options(p)
    p.set_defaults(func=cmd_robust)

    p = sub.add_parser("disturb", help="the paper's 137 g load and EM disturbance experiment")
    p.add_argument("--weights", default="gru", help="fc, gru, lstm or FILE.json")
    p.add_argument("--load-g", type=float, default=experiments.LOAD_G)
    p.add_argument("--path", default=experiments.DISTURB_PATH,
                   help="point (hold the Eight's centre; default), eight, pringle, line or "
                        "FILE.csv (track it)")
    p.add_argument("--plot", help="write the disturbance figure here (PNG, needs matplotlib)")
    controller_options(p)
    p.set_defaults(func=cmd_disturb)

    p = sub.add_parser("figures", help="write the docs' figures (PNG, needs matplotlib)")
    p.add_argument("--out", default="docs/figures")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", help="write the list of figures as JSON here ('-': stdout)")
    p.set_defaults(func=cmd_figures)

    p = sub.add_parser("golden", help="record golden episodes, or replay them in every runtime")
    p.add_argument("action", choices=("record", "verify"))
    p.add_argument("files", nargs="*", help="verify: golden files (default: tests/golden/*)")
    p.add_argument("--out-dir", default=str(golden.GOLDEN_DIR), help="record: folder")
    p.add_argument("--steps", type=int, help="verify: only the first STEPS of each episode")
    p.add_argument("--runtimes", nargs="+", default=list(golden.RUNTIMES),
                   help=f"verify: some of {', '.join(golden.RUNTIMES)}")
    p.add_argument("--json", help="verify: write the full report here ('-': stdout)")
    p.set_defaults(func=cmd_golden)

    p = sub.add_parser("install-micropython",
                       help="install the pinned MicroPython WebAssembly build (npm ci)")
    p.set_defaults(func=cmd_install_micropython)

    p = sub.add_parser("demo", help="the main job: the shipped GRU tracks the Eight on the twin")
    p.add_argument("--out", default=".", help="folder for demo_eight.csv and demo_eight.png")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("deploy", help="copy the ESP32 application onto a board (mpremote)")
    p.add_argument("--port", required=True, help="the board's serial port, e.g. /dev/ttyUSB0")
    p.add_argument("--mpy", action="store_true",
                   help="compile nlsoft with mpy-cross -march=xtensawin first")
    p.add_argument("--weights", default="gru", help="fc, gru, lstm or FILE.json")
    p.add_argument("--path", default="eight", help="eight, pringle, line, point or FILE.csv")
    p.add_argument("--seconds", type=float, help="path length (default: its own)")
    p.add_argument("--neutral-mm", type=float, nargs=3, metavar=("Y0", "Y1", "Y2"),
                   help="the rig's measured neutral point [mm] (default: the twin's)")
    p.add_argument("--u0-deg", type=float, nargs=2, metavar=("U1", "U2"),
                   help="start pose [deg] (default: the twin's, -70 -50)")
    p.add_argument("--stage", help="local staging folder (default: build/esp32 in the "
                   "repository)")
    p.add_argument("--dry-run", action="store_true",
                   help="print the files and mpremote commands; touch nothing")
    p.set_defaults(func=cmd_deploy)

    p = sub.add_parser("footprint", help="flash, code, heap, array work and step time per "
                                         "model and mode (MicroPython and CPython)")
    p.add_argument("--steps", type=int, default=footprint.STEPS,
                   help="measured steps per golden episode (MicroPython, counts)")
    p.add_argument("--warmup", type=int, default=footprint.WARMUP,
                   help="steps before the measured ones")
    p.add_argument("--host-steps", type=int, default=footprint.HOST_STEPS,
                   help="steps timed under CPython")
    p.add_argument("--jobs", type=int, default=1, help="MicroPython interpreters at once")
    p.add_argument("--json", help="write the full report here ('-': stdout)")
    p.set_defaults(func=cmd_footprint)

    p = sub.add_parser("hil", help="hardware in the loop: the twin here, the controller on the "
                                    "board (or a simulated one)")
    p.add_argument("--port", help="the board's link port (config.LINK_UART), e.g. /dev/ttyUSB1")
    p.add_argument("--simulate-device", action="store_true",
                   help="run the board's code under CPython behind a pty pair instead")
    p.add_argument("--weights", default="gru", help="fc, gru, lstm or FILE.json, uploaded to the "
                   "board")
    p.add_argument("--path", default="eight", help="eight, pringle, line, point or FILE.csv")
    p.add_argument("--seconds", type=float, default=None, help="path length (default: its own)")
    p.add_argument("--rate", type=float, default=120.0,
                   help="host loop [Hz]; 0: as fast as the board answers (lockstep)")
    p.add_argument("--csv", help="write the run (reference, position, estimate, commands) here")
    controller_options(p)
    p.set_defaults(func=cmd_hil)

    p = sub.add_parser("log", help="record the board's sensor and command stream (LINK_STREAM)")
    p.add_argument("--port", required=True, help="the board's link port")
    p.add_argument("--out", required=True, help="FILE.csv or FILE.npz, the format train reads")
    p.add_argument("--seconds", type=float, default=None, help="stop after this long")
    p.set_defaults(func=cmd_log)

    return parser


def _one_line(error) -> str:
    """The error's text on one line: line breaks written as \\n."""
    return str(error).replace("\r", "\\r").replace("\n", "\\n")


def main(argv=None) -> int:
    global _json_stdout
    parser = build_parser()
    args, extra = parser.parse_known_args(argv)
    if getattr(args, "func", None) is cmd_golden and args.action == "verify":
        # golden verify --steps 2 FILE: argparse fills the files positional (nargs *) at the
        # first option, empty, and leaves the files after it over
        if "--" in extra:  # golden verify --steps 2 -- FILE: all after it are files
            i = extra.index("--")
            args.files += extra[i + 1:]
            extra = extra[:i]
        args.files += [a for a in extra if not a.startswith("-")]
        extra = [a for a in extra if a.startswith("-")]
    if extra:
        parser.error(f"unrecognized arguments: {' '.join(extra)}")
    _json_stdout = sys.stdout
    # With --json - or --csv -, standard output carries that file alone (it parses);
    # summaries go to stderr.
    to_stdout = (getattr(args, "json", None), getattr(args, "csv", None))
    summary = sys.stderr if "-" in to_stdout else sys.stdout
    try:
        _check_common(args)
        with contextlib.redirect_stdout(summary):
            return args.func(args)
    except InputError as e:  # one line, even for a file name with a newline in it
        sys.stderr.write(f"nlsoft-min: error: {_one_line(e)}\n")
        return 2
    except MemoryError as e:  # an input that asks for more than the machine has
        sys.stderr.write(f"nlsoft-min: error: out of memory: the input asks for more than "
                         f"this machine has ({_one_line(e) or 'MemoryError'})\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("nlsoft-min: interrupted\n")
        return 130
