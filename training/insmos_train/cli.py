"""Command line of the training sidecar: ``python training/train.py COMMAND ...``."""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path


def _simulate(args) -> int:
    from .sim import simulate

    t0 = time.perf_counter()
    seq_dir = simulate.simulate_sequence(args.out, sequence=args.sequence, scans=args.scans, seed=args.seed,
                                         sensor=args.sensor, scenario=args.scenario, progress=not args.quiet,
                                         sweep=args.sweep)
    elapsed = time.perf_counter() - t0
    print(f"wrote {args.scans} {args.sensor} scans ({args.scenario}) to {seq_dir} in {elapsed:.1f} s "
          f"({elapsed / max(args.scans, 1):.2f} s/scan)")
    return 0


def _simstats(args) -> int:
    from .sim import statistics

    columns = []
    for label, dirs in (("real", args.real), (args.sim_label, args.sim)):
        if dirs:
            columns.append((label, statistics.sequence_statistics(dirs, every=args.every, max_scans=args.scans)))
    for item in args.also:
        label, sep, path = item.partition("=")
        if not sep:
            raise SystemExit(f"simstats: --also {item!r}: expected LABEL=stats.json")
        columns.append((label, json.loads(Path(path).read_text())))
    if not columns:
        raise SystemExit("simstats: give --real and/or --sim sequence folders")
    statistics.write_comparison(args.out, columns)
    print(statistics.comparison_table(columns))
    if args.shadow:
        shadows = [(label, statistics.blocked_beams(dirs, every=args.every, max_scans=args.scans))
                   for label, dirs in (("real", args.real), (args.sim_label, args.sim)) if dirs]
        statistics.shadow_figure(Path(args.out) / "shadow.png", shadows)
        for label, blocked in shadows:
            print(f"{label}: lowest rings blocked by the vehicle, 3° azimuth bins from -180°: "
                  f"{', '.join(map(str, blocked.tolist()))}")
    print(f"wrote {args.out}/comparison.md, comparison.png{', shadow.png' if args.shadow else ''} and "
          f"stats_<label>.json")
    return 0


def _dataset(args) -> int:
    from .recipes import make_dataset

    t0 = time.perf_counter()
    make_dataset(args.out, args.recipe, args.jobs, args.splits)
    print(f"dataset {args.recipe} ready under {args.out} ({time.perf_counter() - t0:.0f} s)")
    return 0


def _evaluate(args) -> int:
    from .evaluate import dump_json, evaluate, format_report

    result = evaluate(args.predictions, args.sequence, first=args.first)
    print(dump_json(result) if args.json else format_report(result))
    return 0


def _baseline(args) -> int:
    from .baseline import FreeSpaceConfig, baseline_sequence

    cfg = FreeSpaceConfig(min_votes=args.min_votes)
    out = baseline_sequence(args.sequence, args.out, n_scans=args.n_scans, first=args.first, last=args.last, cfg=cfg,
                            progress=not args.quiet)
    print(f"wrote the free-space baseline's labels to {out}")
    return 0


def _autolabel(args) -> int:
    from .autolabel import AutolabelConfig, autolabel_sequence, format_summary

    values = {}
    for item in args.set:
        if "=" not in item:
            raise ValueError(f"--set {item!r} is not key=value")
        key, raw = item.split("=", 1)
        values[key] = json.loads(raw)
    t0 = time.perf_counter()
    summary = autolabel_sequence(args.sequence, args.out, AutolabelConfig().with_values(**values), progress=not args.quiet)
    elapsed = time.perf_counter() - t0
    print(f"autolabel: {format_summary(summary)} -> {args.out} in {elapsed:.1f} s "
          f"({elapsed / max(summary['scans'], 1):.2f} s/scan)")
    return 0


def _fit(args) -> int:
    from .config import load_config
    from .fit import fit

    cfg = load_config(args.config, args.set)
    if args.min_label_confidence is not None:
        cfg["train"]["min_label_confidence"] = args.min_label_confidence
    if args.threads:
        import torch
        torch.set_num_threads(args.threads)
    fit(cfg, args.train, args.val, args.out, device=args.device, resume=args.resume,
        progress=not args.quiet, max_steps=args.max_steps, init=args.init,
        explicit=[item.partition("=")[0] for item in args.set or []])
    return 0


def _class_values(items, option) -> dict:
    """["Car=0.3", ...] -> {"Car": 0.3, ...}; the classes are checked by the model's list."""
    values = {}
    for item in items:
        name, sep, value = item.partition("=")
        try:
            values[name] = float(value)
        except ValueError:
            sep = ""
        if not sep or not name:
            raise SystemExit(f"{option}: expected CLASS=VALUE, got {item!r}")
    return values


def _predict(args) -> int:
    from .predict import predict_sequence

    summary = predict_sequence(args.model, args.sequence, args.out, refine=not args.no_refine, first=args.first,
                               last=args.last, device=args.device, threads=args.threads, progress=not args.quiet,
                               min_box_score=_class_values(args.min_box_score, "--min-box-score"),
                               answer_every=args.answer_every)
    print(f"wrote {len(summary['scans'])} scans to {args.out}; median {summary['median_total_ms']:.1f} ms a scan")
    return 0


def _export(args) -> int:
    from .export import export_model, load_any, load_checkpoint, portable_path, write_fixtures

    model = load_any(args.checkpoint)
    info = {}
    if Path(args.checkpoint).suffix == ".pt":
        info = dict(checkpoint=portable_path(args.checkpoint), **load_checkpoint(args.checkpoint).get("info", {}))
    if args.note:
        info["note"] = args.note
    json_path, st_path = export_model(model, args.out, info)
    print(f"exported {json_path} and {st_path} ({st_path.stat().st_size / 1e6:.2f} MB)")
    if args.fixtures:
        if not args.sequence:
            raise SystemExit("--fixtures needs --sequence")
        out = write_fixtures(model, args.sequence, args.fixtures, last_scan=args.scan, first_scan=args.first)
        print(f"wrote parity fixtures for scan {args.scan} to {out}")
    return 0


def _calibrate(args) -> int:
    from .calibrate import calibrate, format_result

    result = calibrate(args.model, args.val_sequences, warmup=args.warmup, scans=args.scans, write=args.write,
                       boxes_only=args.boxes_only, predictions=args.predictions,
                       min_confidence=args.min_label_confidence)
    print(format_result(result))
    print(f"wrote the choice into {args.model}" if args.write else "(not written: add --write)")
    return 0


def _init(args) -> int:
    import torch

    from .config import load_config
    from .export import export_model
    from .network import InsMOS

    torch.manual_seed(args.seed)
    model = InsMOS(load_config(args.config, args.set)).eval()
    json_path, st_path = export_model(model, args.out, dict(note=f"random initial weights, seed {args.seed}"))
    print(f"exported an untrained {args.config} model to {json_path} and {st_path}")
    return 0


def _report(args) -> int:
    if args.only_real or not args.data:
        from .report_real import update_real_section

        if not args.real:
            raise ValueError("give --data (the simulated dataset), --real SEQDIR, or both")
        out = update_real_section(args.out, args.model, args.real, args.work, args.figures, offline=args.offline)
        print(f"wrote the real-scans section of {out}")
        return 0
    from .report import write_report

    notes = Path(args.notes).read_text() if args.notes else ""
    out = write_report(args.model, args.data, args.out, args.work, args.figures, offline=args.offline,
                       ablation_runs=args.ablation_runs, real=args.real or (), scans=args.scans,
                       ablation_scans=args.ablation_scans, training_notes=notes, training_run=args.training_run,
                       warmup=args.warmup)
    print(f"wrote {out}")
    return 0


def _macs(args) -> int:
    from .macs import count_macs, format_macs

    report = count_macs(args.config, args.sequence, args.scan, args.set)
    print(json.dumps(report, indent=1) if args.json else format_macs(report))
    return 0


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="train.py", description=__doc__)
    sub = p.add_subparsers(dest="command", required=True)

    try:
        from .sim.simulate import SCENARIOS, SENSORS
    except ImportError:  # the simulator module is optional for every other command
        SCENARIOS = SENSORS = None

    s = sub.add_parser("simulate", help="write a simulated LiDAR sequence in the SemanticKITTI layout")
    s.add_argument("--out", required=True, help="dataset root; the sequence goes to OUT/sequences/SEQ")
    s.add_argument("--sequence", default="00")
    s.add_argument("--scans", type=int, default=200)
    s.add_argument("--seed", type=int, default=1)
    s.add_argument("--sensor", default="hdl64", choices=SENSORS)
    s.add_argument("--scenario", default="urban", choices=SCENARIOS)
    s.add_argument("--sweep", action="store_true",
                   help="cast each scan over its 0.1 s revolution (rolling shutter, objects and ego moving, not "
                        "de-skewed, like KITTI's scans); per-point times in times/NNNNNN.bin (docs/SIMULATOR.md)")
    s.add_argument("--quiet", action="store_true")
    s.set_defaults(run=_simulate)

    st = sub.add_parser("simstats", help="sensor statistics of real and simulated sequences side by side "
                                         "(rings, return rate, dropout, range noise, ground, intensity)")
    st.add_argument("--real", action="append", default=[], help="real sequence folder (repeatable, pooled)")
    st.add_argument("--sim", action="append", default=[], help="simulated sequence folder (repeatable, pooled)")
    st.add_argument("--sim-label", default="simulated", help="column name of the --sim sequences")
    st.add_argument("--also", action="append", default=[],
                    help="LABEL=stats.json: a column from an earlier run (e.g. the simulator before a change)")
    st.add_argument("--shadow", action="store_true",
                    help="also measure the vehicle's own shadow (lowest rings blocked, by azimuth): OUT/shadow.png")
    st.add_argument("--every", type=int, default=1, help="measure every K-th scan")
    st.add_argument("--scans", type=int, default=None, help="at most SCANS scans of each sequence")
    st.add_argument("--out", required=True, help="writes OUT/comparison.md, comparison.png, stats_<label>.json")
    st.set_defaults(run=_simstats)

    d = sub.add_parser("dataset", help="simulate every sequence of a data recipe (training/val/test splits)")
    d.add_argument("--out", required=True, help="root; sequences go to OUT/<split>/sequences/<XX>")
    d.add_argument("--recipe", default="default")
    d.add_argument("--jobs", type=int, default=1, help="sequences simulated in parallel")
    d.add_argument("--splits", nargs="*", default=None, help="only these splits")
    d.set_defaults(run=_dataset)

    e = sub.add_parser("evaluate", help="moving IoU (and box AP) of predictions against a sequence's labels")
    e.add_argument("--predictions", required=True, help="folder with predictions/*.label [and boxes/*.txt]")
    e.add_argument("--sequence", required=True, help="sequence folder with labels/ (and boxes/)")
    e.add_argument("--first", type=int, default=0, help="count scans from this index on (skip a warm-up)")
    e.add_argument("--json", action="store_true")
    e.set_defaults(run=_evaluate)

    b = sub.add_parser("baseline", help="the training-free free-space (visibility) check over a sequence: "
                                        "labels to compare the model with (evaluate --predictions OUT)")
    b.add_argument("--sequence", required=True)
    b.add_argument("--out", required=True, help="writes OUT/predictions/*.label")
    b.add_argument("--n-scans", type=int, default=10, help="window: the current scan and up to N - 1 earlier ones")
    b.add_argument("--min-votes", type=int, default=2, help="earlier scans that must have seen through a point")
    b.add_argument("--first", type=int, default=0)
    b.add_argument("--last", type=int, default=None)
    b.add_argument("--quiet", action="store_true")
    b.set_defaults(run=_baseline)

    a = sub.add_parser("autolabel", help="offline moving labels, boxes and per-point confidence of an unlabelled "
                                         "sequence (scans + poses) from past and future scans (docs/TRAINING.md, Autolabel)")
    a.add_argument("sequence", help="sequence folder (velodyne/, poses.txt[, calib.txt, times.txt])")
    a.add_argument("--out", required=True, help="output sequence folder: labels/, boxes/, confidence/, a link to "
                                                "the scans, poses; fit --train and evaluate --predictions read it")
    a.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE",
                   help="parameters of insmos_train.autolabel.AutolabelConfig, e.g. window=5 free_space.margin=0.4")
    a.add_argument("--quiet", action="store_true")
    a.set_defaults(run=_autolabel)

    f = sub.add_parser("fit", help="train a model")
    f.add_argument("--config", default="lite", help="config name in training/configs or a .json path")
    f.add_argument("--train", nargs="+", required=True, help="dataset roots or sequence folders")
    f.add_argument("--val", nargs="*", default=[], help="validation roots or sequence folders")
    f.add_argument("--out", required=True, help="run folder (checkpoints, log.csv)")
    f.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="config overrides, e.g. train.epochs=3")
    f.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    f.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    f.add_argument("--max-steps", type=int, default=None, help="stop after this many optimizer steps")
    f.add_argument("--init", default=None, metavar="MODEL",
                   help="start from the tensors of this checkpoint (.pt) or exported model (.json) where "
                        "names and shapes match (fine-tuning)")
    f.add_argument("--min-label-confidence", type=float, default=None, metavar="C",
                   help="ignore in the loss the points whose confidence/NNNNNN.bin (train.py autolabel) is below C "
                        "(the config's train.min_label_confidence)")
    f.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    f.add_argument("--quiet", action="store_true")
    f.set_defaults(run=_fit)

    r = sub.add_parser("predict", help="run a model over a sequence, writing labels and boxes")
    r.add_argument("--model", required=True, help="checkpoint (.pt) or exported model (.json)")
    r.add_argument("--sequence", required=True)
    r.add_argument("--out", required=True)
    r.add_argument("--no-refine", action="store_true", help="skip the instance-based refinement")
    r.add_argument("--first", type=int, default=0)
    r.add_argument("--last", type=int, default=None)
    r.add_argument("--device", default="cpu")
    r.add_argument("--threads", type=int, default=None)
    r.add_argument("--quiet", action="store_true")
    r.add_argument("--min-box-score", action="append", default=[], metavar="CLASS=VALUE",
                   help="answer only boxes of CLASS (Car, Pedestrian, Cyclist) scoring at least VALUE, over the "
                        "model's detector.min_box_score (repeatable; CLASS=0 answers every box of the class)")
    r.add_argument("--answer-every", type=int, default=1, metavar="K",
                   help="answer only scans FIRST, FIRST+K, ...; the others join the window unanswered, as in the node "
                        "when it cannot keep up with its sensor (only the answered scans are written)")
    r.set_defaults(run=_predict)

    x = sub.add_parser("export", help="checkpoint -> NAME.json + NAME.safetensors [+ parity fixtures]")
    x.add_argument("--checkpoint", required=True, help="checkpoint (.pt) or an exported .json")
    x.add_argument("--out", required=True, help="NAME.json")
    x.add_argument("--fixtures", default=None, help="folder for the C++ parity fixtures")
    x.add_argument("--sequence", default=None, help="sequence the fixtures are computed on")
    x.add_argument("--scan", type=int, default=5, help="scan whose intermediate tensors are recorded")
    x.add_argument("--first", type=int, default=0, help="first scan run before it (refinement history)")
    x.add_argument("--note", default=None, help="free text stored in the model's training info")
    x.set_defaults(run=_export)

    c = sub.add_parser("calibrate", help="choose an exported model's decision threshold and refinement beta0, theta1, alpha_static on "
                                         "validation sequences (docs/TRAINING.md, Calibration) and write them into its .json")
    c.add_argument("--model", required=True, help="exported NAME.json")
    c.add_argument("val_sequences", nargs="+", help="validation sequence folders (SemanticKITTI layout, labelled or "
                                                    "autolabelled: train.py autolabel, whose boxes take no part)")
    c.add_argument("--warmup", type=int, default=9, help="scans run but not counted at the start of each sequence")
    c.add_argument("--scans", type=int, default=40, help="counted scans a sequence (from --warmup on)")
    c.add_argument("--write", action="store_true", help="store the choice in the model's .json")
    c.add_argument("--boxes-only", action="store_true",
                   help="choose only the per-class detector.min_box_score (the decision and refinement stay)")
    c.add_argument("--predictions", nargs="+", default=None, metavar="PRED",
                   help="with --boxes-only: the boxes of earlier runs, PRED/boxes/*.txt, one folder per validation "
                        "sequence in their order (predict or insmos_offline with --min-box-score CLASS=0 for every "
                        "class), instead of a network pass")
    c.add_argument("--min-label-confidence", type=float, default=0.0, metavar="C",
                   help="points of an autolabelled validation sequence (train.py autolabel) whose confidence is "
                        "below C are not counted, as fit --min-label-confidence ignores them (0: every point)")
    c.set_defaults(run=_calibrate)

    i = sub.add_parser("init", help="export an untrained model (random weights), e.g. for tests")
    i.add_argument("--config", default="tiny")
    i.add_argument("--out", required=True, help="NAME.json")
    i.add_argument("--seed", type=int, default=0)
    i.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    i.set_defaults(run=_init)

    rp = sub.add_parser("report", help="tables and pictures of docs/RESULTS.md from a model and a dataset")
    rp.add_argument("--model", required=True, help="the model to report (.json or .pt)")
    rp.add_argument("--data", default=None, help="root made by `train.py dataset` (test/, generalization/); without "
                    "it only the real-scans section of --out is regenerated")
    rp.add_argument("--out", default="docs/RESULTS.md")
    rp.add_argument("--figures", default="docs/figures")
    rp.add_argument("--work", default=str(Path.home() / ".cache" / "insmos" / "report"), help="prediction cache")
    rp.add_argument("--offline", default=None, help="insmos_offline binary for the C++ column")
    rp.add_argument("--ablation-runs", default=None, help="folder with one fit run per ablation config")
    rp.add_argument("--real", "--real-kitti", action="append", default=[], metavar="SEQDIR",
                    help="a real sequence folder (KITTI layout; labels/ and silver_labels/ scored where present): "
                         "a subsection of \"Real scans\" each; repeatable")
    rp.add_argument("--only-real", action="store_true",
                    help="regenerate only the real-scans section of --out (between its marker comments), the rest "
                         "of the page as it is")
    rp.add_argument("--scans", type=int, default=None, help="SCANS scans of every simulated sequence (default all)")
    rp.add_argument("--ablation-scans", type=int, default=80, help="K scans of every test sequence for the ablation")
    rp.add_argument("--warmup", type=int, default=0,
                    help="predict but do not count the first W scans of every simulated sequence (W = N - 1 = 9: "
                         "every counted scan has a full window); --scans counts from there")
    rp.add_argument("--training-run", nargs="+", default=None,
                    help="the model's fit run folder(s) (config.json, log.csv): one, or its stages in order")
    rp.add_argument("--notes", default=None, help="markdown file inserted after the title (training details)")
    rp.set_defaults(run=_report)

    m = sub.add_parser("macs", help="multiply-adds per module of a config on a real window")
    m.add_argument("--config", default="lite")
    m.add_argument("--sequence", required=True)
    m.add_argument("--scan", type=int, default=9)
    m.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE")
    m.add_argument("--json", action="store_true")
    m.set_defaults(run=_macs)
    return p


def main(argv=None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.run(args)
    except (FileNotFoundError, ValueError, KeyError) as error:
        print(f"train.py {args.command}: error: {error}", file=sys.stderr)
        return 2
