"""``freesn train localizer``: simulate (or load) data, train the GCN, validate, export ONNX.

    freesn train localizer --samples 60000 --epochs 20 --seed 0 --out models/localizer.onnx
    freesn train localizer --data recorded.npz --epochs 300 --out my_localizer.onnx

Defaults reproduce the first shipped model (``onnx_sha256`` c446c2c8…, 60k × 20 epochs); the
model shipped since the second retrain (issue 14) adds domain randomisation and dense frames —
its metadata (``models/localizer.json``) records the command, and ``LOCALIZER_TRAINING.md`` why.
Simulated training data come from the training struts ``TRAIN_STRUTS`` of variation population
``TRAIN_VARIATION_SEED``.  **Deviation from the paper** (Sec. III-B trains on single-array data
only): the shipped model is trained with half of the samples holding 2, 3 or 5 arrays
(``--multi-share 0.5``).  On this simulator a single-array model does not carry over to several
arrays (other arrays' fields reach into the GCN's receptive field): on the same evaluation
frames the single-array model (``--multi-share 0``, 30k × 12 epochs) scored 0.79° / F1 1.0 for
one array but 2.7° / F1 0.95 for two, 6.0° / F1 0.63 for five and F1 0.01 for twelve; the mixed
model at 30k × 12 0.84° / 1.0, 1.0° / 0.999, 1.27° / 0.989 and 1.94° / 0.959, and the first shipped
mixed model (the defaults, 60k × 20 epochs) 0.55° / 1.0, 0.66° / 1.0, 0.87° / 0.996 and
1.57° / 0.984 (300 frames per case, no dead sensors).  The evaluation
(``freesn eval localizer``) uses other strut ids and another population.  torch is imported only
when this command runs (the ``train`` extra).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from freesn_agent.errors import ConfigError

#: strut ids whose manufacturing variation the shipped model is trained on
TRAIN_STRUTS = tuple(range(8))
#: variation population of the training struts (evaluation uses another)
TRAIN_VARIATION_SEED = 0
#: simulated nodes (per-sensor offset/gain/misalignment draws) the training samples share
TRAIN_NODES = 8
DEFAULT_SAMPLES = 60_000
DEFAULT_EPOCHS = 20
DEFAULT_SEED = 0
DEFAULT_MULTI_SHARE = 0.5
#: world seeds of the randomised training data start here (+ --seed); the selection set's at
#: :data:`.randomise.SELECT_SEED`
RANDOMISE_SEED = 5000


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("target", choices=["localizer"], help="what to train")
    p.add_argument("--samples", type=int, default=DEFAULT_SAMPLES, help="simulated samples")
    p.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS)
    p.add_argument("--seed", type=int, default=DEFAULT_SEED, help="data, init and shuffle seed")
    p.add_argument("--out", default="models/localizer.onnx", help="ONNX file to write")
    p.add_argument("--data", default=None, help="train on this data file (.npz) instead")
    p.add_argument("--width", type=int, default=48, help="hidden width")
    p.add_argument("--threads", type=int, default=1, help="torch threads (1: the CPU is shared)")
    p.add_argument(
        "--multi-share",
        type=float,
        default=DEFAULT_MULTI_SHARE,
        help="share of simulated samples with 2, 3 or 5 arrays (0 = single-array, as the paper; "
        "the shipped model uses 0.5, see the module docstring)",
    )
    p.add_argument(
        "--randomise",
        type=float,
        default=0.0,
        help="share of simulated samples from domain-randomised worlds (randomise.py, "
        "LOCALIZER_TRAINING.md; 0 = nominal physics only)",
    )
    p.add_argument(
        "--dense-share",
        type=float,
        default=0.0,
        help="share of the nominal samples with 6-12 arrays, icosahedral placement (as the "
        "evaluation's 12-array case; 0 = none, as the shipped model)",
    )
    p.add_argument(
        "--randomised-weight",
        type=float,
        default=1.0,
        help="loss weight of a randomised sample relative to a nominal one (1 = equal)",
    )
    p.add_argument(
        "--worlds", type=int, default=16, help="randomised worlds (one strut, two tables each)"
    )
    p.add_argument(
        "--init",
        default=None,
        metavar="MODEL",
        help="fine-tune from this ONNX model (its weights and normalisation)",
    )
    p.add_argument("--lr", type=float, default=None, help="initial learning rate (default 2e-3)")
    p.add_argument(
        "--select-samples",
        type=int,
        default=0,
        help="frames of the held-out selection set (randomise.selection_data) that pick the "
        "checkpoint; 0 = keep the last epoch",
    )
    p.add_argument("--quiet", action="store_true", help="no progress lines on stderr")


def simulate(
    samples: int,
    seed: int,
    multi_share: float = 0.0,
    randomise: float = 0.0,
    worlds: int = 16,
    dense_share: float = 0.0,
) -> Any:
    """Training data from the simulator: ``samples`` frames, strut ids :data:`TRAIN_STRUTS`; a
    share ``randomise`` of them from ``worlds`` domain-randomised worlds (:mod:`.randomise`), one
    training strut each in turn (two response tables per world).  Of the nominal frames a share
    ``dense_share`` holds 6–12 arrays (icosahedral placement, seed + 4), the rest split by
    ``multi_share`` as before.  The randomised frames come last (:func:`randomised_mask`)."""
    from .dataset import generate
    from .randomise import concat_padded, generate_randomised

    n_dr = round(samples * randomise)
    n_dense = round((samples - n_dr) * dense_share)
    n_nom = samples - n_dr - n_dense
    n_multi = round(n_nom * multi_share)
    kw: dict[str, Any] = {
        "strut_ids": TRAIN_STRUTS,
        "variation_seed": TRAIN_VARIATION_SEED,
        "n_nodes": TRAIN_NODES,
    }
    parts = []
    if n_nom - n_multi:
        parts.append(generate(n_nom - n_multi, n_arrays=1, seed=seed, **kw))
    if n_multi:
        for j, k in enumerate((2, 3, 5)):
            n = n_multi // 3 + (1 if j < n_multi % 3 else 0)
            if n:
                parts.append(generate(n, n_arrays=k, seed=seed + 1 + j, **kw))
    if n_dense:
        parts.append(
            generate(n_dense, n_arrays=(6, 12), seed=seed + 4, placement="icosahedral", **kw)
        )
    if n_dr:
        parts.append(
            generate_randomised(
                n_dr,
                TRAIN_STRUTS,
                TRAIN_VARIATION_SEED,
                RANDOMISE_SEED + seed,
                n_worlds=worlds,
                struts_per_world=1,
                multi_share=multi_share,
            )
        )
    if len(parts) == 1 and not n_dr:
        return parts[0]
    return concat_padded(parts, {"parts": [p.meta for p in parts], "randomised_samples": n_dr})


def randomised_mask(data: Any) -> Any:
    """``(M,)`` bool: the samples of :func:`simulate`'s result that come from randomised worlds
    (the last ``meta["randomised_samples"]``)."""
    import numpy as np

    mask = np.zeros(len(data), dtype=bool)
    n_dr = int(data.meta.get("randomised_samples", 0))
    if n_dr:
        mask[len(data) - n_dr :] = True
    return mask


def run(args: argparse.Namespace) -> int:
    if args.samples < 10:
        raise ConfigError(f"--samples must be >= 10, got {args.samples}")
    if args.epochs < 1:
        raise ConfigError(f"--epochs must be >= 1, got {args.epochs}")
    if not 0.0 <= args.multi_share <= 1.0:
        raise ConfigError(f"--multi-share must lie in [0, 1], got {args.multi_share}")
    if not 0.0 <= args.randomise <= 1.0:
        raise ConfigError(f"--randomise must lie in [0, 1], got {args.randomise}")
    if not 0.0 <= args.dense_share <= 1.0:
        raise ConfigError(f"--dense-share must lie in [0, 1], got {args.dense_share}")
    if args.randomised_weight <= 0.0:
        raise ConfigError(f"--randomised-weight must be > 0, got {args.randomised_weight}")
    if args.worlds < 1 or args.select_samples < 0:
        raise ConfigError("--worlds must be >= 1 and --select-samples >= 0")
    if args.init is not None and not Path(args.init).is_file():
        raise ConfigError(f"--init: no such model file: {args.init}")
    from . import datafile
    from .train import TrainConfig, export_onnx, train

    def log(msg: str) -> None:
        if not args.quiet:
            print(msg, file=sys.stderr, flush=True)

    t0 = time.perf_counter()
    if args.data is not None:
        data = datafile.load(args.data)
        dataset: dict[str, Any] = {
            "source": "file",
            "path": str(args.data),
            "samples": len(data),
            "file_meta": data.meta,
        }
    else:
        data = simulate(
            args.samples,
            args.seed,
            args.multi_share,
            args.randomise,
            args.worlds,
            args.dense_share,
        )
        dataset = {
            "source": "freesn_lab.localizer.dataset.generate",
            "samples": len(data),
            "arrays": "1" if args.multi_share == 0 else f"1 + {args.multi_share:.0%} with 2/3/5",
            "strut_ids": list(TRAIN_STRUTS),
            "variation_seed": TRAIN_VARIATION_SEED,
            "n_nodes": TRAIN_NODES,
            "seed": args.seed,
            "randomised_share": args.randomise,
            "dense_share": args.dense_share,
            "randomised_weight": args.randomised_weight,
            "generator_meta": data.meta,
        }
        if args.randomise:
            from .randomise import RANGES

            dataset["randomised"] = {"worlds": args.worlds, "ranges": RANGES.to_dict()}
    select = None
    if args.select_samples:
        from .randomise import SELECT_STRUTS, SELECT_VARIATION_SEED, selection_data

        select = selection_data(args.select_samples)
        dataset["selection_set"] = {
            "samples": len(select),
            "strut_ids": list(SELECT_STRUTS),
            "variation_seed": SELECT_VARIATION_SEED,
            "source": "freesn_lab.localizer.randomise.selection_data",
        }
    gen_s = time.perf_counter() - t0
    log(f"data: {len(data)} samples in {gen_s:.1f} s")
    cfg = TrainConfig(
        epochs=args.epochs,
        seed=args.seed,
        width=args.width,
        threads=args.threads,
        init=args.init or "",
        **({"lr": args.lr} if args.lr is not None else {}),
    )
    weight = None
    if args.data is None and args.randomised_weight != 1.0:
        weight = np.where(randomised_mask(data), args.randomised_weight, 1.0)
    res = train(data, cfg, log=log, select=select, sample_weight=weight)
    cmd = (
        f"freesn train localizer --samples {args.samples} --epochs {args.epochs} "
        f"--seed {args.seed} --width {args.width} --multi-share {args.multi_share}"
        + (f" --randomise {args.randomise} --worlds {args.worlds}" if args.randomise else "")
        + (f" --dense-share {args.dense_share}" if args.dense_share else "")
        + (
            f" --randomised-weight {args.randomised_weight}"
            if args.randomised_weight != 1.0
            else ""
        )
        + (f" --init {args.init}" if args.init else "")
        + (f" --lr {args.lr}" if args.lr is not None else "")
        + (f" --select-samples {args.select_samples}" if args.select_samples else "")
        + (f" --data {args.data}" if args.data else "")
    )
    side = export_onnx(
        res, args.out, {"dataset": dataset, "command": cmd, "data_seconds": round(gen_s, 1)}
    )
    out = {
        "out": str(Path(args.out)),
        "onnx_bytes": side["onnx_bytes"],
        "onnx_sha256": side["onnx_sha256"],
        "train_seconds": side["train_seconds"],
        "val_metrics": side["val_metrics"],
        **({"select_metrics": side["select_metrics"]} if "select_metrics" in side else {}),
    }
    print(json.dumps(out, indent=2))
    return 0
