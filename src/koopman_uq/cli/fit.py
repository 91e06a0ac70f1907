"""`koopman-uq fit`: fit a Koopman model on the training split of a data file."""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path

import click

SPLIT_FRACTIONS = (0.7, 0.2, 0.1)
_EDMD_ONLY = ("kernel", "centers")
_AE_ONLY = ("hidden", "lifted", "training", "device", "max_iter")


@click.command("fit")
@click.option("--data", "data_path", required=True, type=click.Path(dir_okay=False),
              help="Data file (.npz: x, u, dt).")
@click.option("--model", "kind", required=True, type=click.Choice(["edmd", "autoencoder"]),
              help="Model kind.")
@click.option("--out", "out_dir", required=True, type=click.Path(file_okay=False),
              help="Model folder to write (model.json + arrays).")
@click.option("--seed", type=int, default=0, show_default=True,
              help="Model seed (RBF centers / network initialisation).")
@click.option("--split-seed", type=int, default=0, show_default=True,
              help="Seed of the 70/20/10 train/validation/test split by trajectory.")
@click.option("--kernel", type=click.Choice(["r2logr", "rlogr"]), default=None,
              help="EDMD: thin-plate kernel (default r2logr).")
@click.option("--centers", type=click.IntRange(min=1), default=None,
              help="EDMD: number of RBF centers (default 100).")
@click.option("--ridge", type=click.FloatRange(min=0), default=0.0, show_default=True,
              help="Tikhonov weight of the least-squares fit.")
@click.option("--regression", type=click.Choice(["lstsq", "tls", "fb"]), default="lstsq", show_default=True,
              help="Lifted fit ([A B] / [Phi Gamma]): least squares, total least squares with exact "
                   "inputs, or forward-backward least squares (tls, fb: less damping bias when the "
                   "recorded states are noisy; need --ridge 0).")
@click.option("--hidden", type=click.IntRange(min=1), default=None,
              help="Autoencoder: hidden width n1 (default 60).")
@click.option("--lifted", type=click.IntRange(min=1), default=None,
              help="Autoencoder: lifted dimension N (default: = hidden).")
@click.option("--training", type=click.Choice(["reconstruction", "koopman"]), default=None,
              help="Autoencoder: the paper's reconstruction training or joint Koopman training.")
@click.option("--device", default=None, help="Autoencoder: torch device for training (default cpu).")
@click.option("--max-iter", type=click.IntRange(min=1), default=None,
              help="Autoencoder: maximum L-BFGS iterations.")
@click.option("--threads", type=click.IntRange(min=1), default=None,
              help="Cap the BLAS (EDMD) / torch (autoencoder) threads of the fit; on a machine busy "
                   "with other work, 1 is often much faster. Default: leave the library settings.")
@click.option("--progress/--no-progress", default=True, show_default=True,
              help="Progress bar on stderr (autoencoder).")
def command(data_path, kind, out_dir, seed, split_seed, kernel, centers, ridge, regression, hidden, lifted,
            training, device, max_iter, threads, progress) -> None:
    """Fit MODEL on the training split of DATA (validation split for early stopping); write OUT."""
    from koopman_uq.data import TrajectorySet
    from koopman_uq.exceptions import ConfigError
    from koopman_uq.models import model_class

    given = {"kernel": kernel, "centers": centers, "hidden": hidden, "lifted": lifted,
             "training": training, "device": device, "max_iter": max_iter}
    foreign = _AE_ONLY if kind == "edmd" else _EDMD_ONLY
    bad = [f"--{k.replace('_', '-')}" for k in foreign if given[k] is not None]
    if bad:
        raise ConfigError(f"{', '.join(bad)} do(es) not apply to --model {kind}")
    out = Path(out_dir)
    _check_out_dir(out)
    data = TrajectorySet.load(data_path)
    train, validation, _test = data.split(SPLIT_FRACTIONS, seed=split_seed)
    bar = None
    if kind == "edmd":
        model = model_class("edmd")(n_centers=100 if centers is None else centers,
                                    kernel=kernel or "r2logr", ridge=ridge, random_state=seed,
                                    n_threads=threads, regression=regression)
    else:
        params = {"hidden": 60 if hidden is None else hidden, "lifted": lifted,
                  "training": training or "reconstruction", "random_state": seed,
                  "device": device or "cpu", "ridge": ridge, "n_threads": threads,
                  "regression": regression}
        if max_iter is not None:
            params["max_iter"] = max_iter
        if progress:
            bar, params["progress"] = _progress_bar()
        model = model_class("autoencoder")(**params)
    try:
        model.fit(train, validation)
    finally:
        if bar is not None:
            bar.close()
    model.fit_info_["split"] = {"fractions": list(SPLIT_FRACTIONS), "seed": split_seed}
    model.fit_info_["data"] = {"file": str(data_path), "n_trajectories": data.n_trajectories,
                               "n_train": train.n_trajectories, "n_validation": validation.n_trajectories,
                               "n_steps": data.n_steps}
    if data.system is not None:  # provenance: certify can rebuild the simulator (system_from_record)
        model.fit_info_["data"]["system"] = data.system
    if data.noise:
        model.fit_info_["data"]["noise"] = {k: v.tolist() for k, v in data.noise.items()}
    _save_replacing(model, out)
    info = model.fit_info_
    extra = ""
    if "condition" in info:
        extra = f", cond {info['condition']:.3g} ({info.get('lstsq_method', 'qr')}, {regression})"
    click.echo(f"fitted {kind} (N = {model.n_lifted_}, {train.n_pairs} training pairs{extra}) in "
               f"{info.get('fit_time_s', float('nan')):.2f} s; spectral radius "
               f"{model.spectral_radius:.6f}; wrote {out}")


def _check_out_dir(out: Path) -> None:
    from koopman_uq.exceptions import ConfigError

    if out.exists() and (not out.is_dir() or (any(out.iterdir()) and not (out / "model.json").is_file())):
        raise ConfigError(f"--out {out} exists and is not a model folder; choose a new folder "
                          "(an existing model folder is replaced)")


def _save_replacing(model, out: Path) -> None:
    """Write into a temporary sibling folder, then swap it into place: a failure leaves either the
    old folder or nothing, never a half-written model (or a stale certificate beside a new model)."""
    out = out.absolute()
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".tmp"))
    old = None
    try:
        model.save(tmp)
        if out.exists():
            old = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".{out.name}.", suffix=".old"))
            os.replace(out, old / "model")
        os.replace(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        if old is not None and (old / "model").exists() and not out.exists():
            os.replace(old / "model", out)
        raise
    finally:
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)


def _progress_bar():
    from tqdm import tqdm

    bar = tqdm(total=None, unit="it", desc="training", leave=False, dynamic_ncols=True)

    def progress(n_done: int, n_total: int, message: str) -> None:
        if bar.total != n_total:
            bar.total = n_total
        bar.n = n_done
        bar.set_postfix_str(message, refresh=False)
        bar.refresh()

    return bar, progress
