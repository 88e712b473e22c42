"""The GPU check: one command, at most 8 minutes, on a machine with CUDA and no network (issue 28 item 4).

    python benchmarks/gpu_check.py --out /tmp/gpu_check                 # on the GPU machine
    python benchmarks/gpu_check.py --out DIR --device cpu --tiny        # the CPU path (the test suite runs it)

Each check is one record of ``<out>/gpu_check.json`` (rewritten after every check, so a run stopped by a time
limit keeps what it measured) and one line of the printed summary; the exit status is 1 when a check failed:

* ``ssd_scan``: the pure-PyTorch chunked SSD scan (:func:`gamdtp.layers.ssd.ssd_scan`, fp32, padding masks) on
  the device against the sequential reference (:func:`~gamdtp.layers.ssd.ssd_scan_reference`) in float64 on
  the CPU: outputs, final states and the gradients of every input;
* ``mamba2``: a :class:`~gamdtp.layers.mamba2.Mamba2` layer of the network's size on the device (fp32) against
  its float64 copy on the CPU: outputs and parameter gradients (the fused mamba-ssm scan where it is installed:
  the record says which ran);
* ``train_step``: the paper's Argoverse 2 configuration (``configs/av2.yaml``, dropout 0 so that the two runs
  are comparable) from the same weights on the same batch of 2, in fp32 and in bf16 autocast
  (``precision: bf16-mixed``): losses and gradients finite, the bf16 loss within 5 % of the fp32 one and the
  gradient vectors' cosine above 0.95, the parameters finite after the AdamW update;
* ``memory``: fp32 training step time (median of ``--repeats`` 3 after a warm-up) and peak memory at batch 2, 8 and 32
  (``--batch-sizes``) against the memory model's prediction (:func:`gamdtp.memory_model.predicted_peak`:
  ``PEAK_FACTOR`` times the kept bytes the model predicts from the batch's sizes, plus the gradients). The model
  is the stored one of the paper configuration (``benchmarks/results/memory_models/av2.json``, fit on a CPU:
  the check is what says whether it holds on the GPU) or, for another configuration (``--tiny``), one fit now on
  the check's scenes on the device, as a run fits its own at its start; ``--estimate`` compares with the sum of
  the batch's scenes' kept bytes at batch 1 instead. The record names the prediction used; the check fails where
  a measured peak is more than 25 % off it; a batch that does not fit is recorded as out of memory;
* ``compile``: ``torch.compile`` (inductor) of a Mamba2 layer on CUDA: the warm-up (first forward and backward)
  seconds, the steady-state ms against eager, and the outputs against eager (CUDA only: skipped on a CPU).

Scenes: generated Argoverse 2 scenes (:mod:`datamodules.synthetic`, nothing downloaded) or, with ``--data-root``,
the real ones of an Argoverse 2 folder (its train and val splits, repeated to fill the largest batch).
``--tiny`` is the CPU path of the test suite: the tiny model of ``configs/cpu_tiny.yaml`` on small uniform scenes.
"""

from __future__ import annotations

import argparse
import copy
import json
import math
import statistics
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.data import Batch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from datamodules.graph import build_graph  # noqa: E402
from datamodules.transforms import TargetBuilder  # noqa: E402
from gamdtp.layers.mamba2 import Mamba2  # noqa: E402
from gamdtp.layers.ssd import ssd_scan, ssd_scan_reference  # noqa: E402
from gamdtp.layers.ssd_backends import mamba_ssm_available  # noqa: E402
from gamdtp.profiling import TrainingStep, kept_bytes, step_memory  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
SCHEMA = "gamdtp.gpu_check/1"
CHECKS = ("ssd_scan", "mamba2", "train_step", "memory", "compile")
TOLERANCE = {
    "ssd_scan": 1e-4,
    "mamba2": 1e-4,
    "mamba2_grad": 1e-3,
    "bf16_loss": 0.05,
    "bf16_cosine": 0.95,
    "memory_ratio": 0.25,
}
"""Relative errors allowed (the largest error over the largest reference value), the bf16 loss's relative
difference, the least cosine of the bf16 and fp32 gradient vectors, and how far a measured peak may be from
the prediction (a share of it)."""
TINY_STEPS = (10, 10)
Predictor = Callable[[nn.Module, Batch], float]


def relative_error(value: Tensor, reference: Tensor) -> float:
    """``max |value - reference| / max |reference|`` (both moved to float64 on the CPU)."""
    value, reference = value.detach().double().cpu(), reference.detach().double().cpu()
    scale = float(reference.abs().max()) if reference.numel() else 0.0
    return float((value - reference).abs().max()) / max(scale, 1e-30) if reference.numel() else 0.0


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _times_ms(call: Callable[[], object], repeats: int, device: torch.device) -> list[float]:
    """Milliseconds of ``repeats`` calls of ``call``, each between device synchronisations."""
    times = []
    for _ in range(repeats):
        _sync(device)
        start = time.perf_counter()
        call()
        _sync(device)
        times.append(1e3 * (time.perf_counter() - start))
    return times


# --- the checks ---------------------------------------------------------------------------------------------


def check_ssd_scan(device: torch.device, tiny: bool) -> dict[str, Any]:
    """The chunked scan on ``device`` in fp32 against the float64 reference on the CPU, with padded rows."""
    torch.manual_seed(0)
    batch, length, heads, head_dim, d_state = (3, 24, 2, 4, 8) if tiny else (16, 200, 8, 32, 64)
    reference = {
        "x": torch.randn(batch, length, heads, head_dim, dtype=torch.float64),
        "dt": F.softplus(torch.randn(batch, length, heads, dtype=torch.float64) - 1.0),
        "A": -torch.empty(heads, dtype=torch.float64).uniform_(1.0, 16.0),
        "B": torch.randn(batch, length, 1, d_state, dtype=torch.float64),
        "C": torch.randn(batch, length, 1, d_state, dtype=torch.float64),
    }
    steps = torch.arange(length)
    mask = torch.stack([steps >= (row * length) // (2 * batch) for row in range(batch)])  # left-padded rows
    grad_out = torch.randn(batch, length, heads, head_dim, dtype=torch.float64)
    results = {}
    for name, inputs in (
        ("reference", {k: v.clone().requires_grad_(True) for k, v in reference.items()}),
        ("device", {k: v.to(device, torch.float32).requires_grad_(True) for k, v in reference.items()}),
    ):
        scan = ssd_scan_reference if name == "reference" else ssd_scan
        y, state = scan(**inputs, chunk_size=64, mask=mask.to(inputs["x"].device))
        ((y * grad_out.to(y)).sum() + state.sum()).backward()
        results[name] = (y, state, {k: v.grad for k, v in inputs.items()})
    (y_ref, s_ref, g_ref), (y, s, g) = results["reference"], results["device"]
    errors = {"y": relative_error(y, y_ref), "final_state": relative_error(s, s_ref)}
    errors.update({f"grad_{k}": relative_error(g[k], g_ref[k]) for k in g_ref})
    worst = max(errors.values())
    return {"ok": worst <= TOLERANCE["ssd_scan"], "relative_errors": errors, "shape": [batch, length, heads, head_dim]}


def check_mamba2(device: torch.device, mamba_kwargs: dict[str, Any], d_model: int, tiny: bool) -> dict[str, Any]:
    """A Mamba2 layer on ``device`` (fp32) against its float64 copy on the CPU: outputs and parameter gradients."""
    torch.manual_seed(0)
    layer = Mamba2(d_model, **mamba_kwargs)
    reference = copy.deepcopy(layer).double()
    rows, length = (4, 12) if tiny else (256, 60)
    x = torch.randn(rows, length, d_model, dtype=torch.float64)
    mask = torch.arange(length) < torch.randint(1, length + 1, (rows, 1))  # right-padded rows
    grad_out = torch.randn(rows, length, d_model, dtype=torch.float64)
    out_ref = reference(x, mask)
    (out_ref * grad_out).sum().backward()
    layer = layer.to(device)
    out = layer(x.to(device, torch.float32), mask.to(device))
    (out * grad_out.to(out)).sum().backward()
    grads = {
        name: relative_error(p.grad, dict(reference.named_parameters())[name].grad)
        for name, p in layer.named_parameters()
    }
    output = relative_error(out, out_ref)
    ok = output <= TOLERANCE["mamba2"] and max(grads.values()) <= TOLERANCE["mamba2_grad"]
    scan = "mamba-ssm (fused)" if device.type == "cuda" and mamba_ssm_available() else "pure PyTorch (ssd_scan)"
    return {"ok": ok, "scan": scan, "relative_error_output": output, "relative_error_grads": grads}


def _flat_grad(module: nn.Module) -> Tensor:
    return torch.cat([p.grad.detach().double().flatten().cpu() for p in module.parameters() if p.grad is not None])


def check_train_step(module: nn.Module, batch: Batch, device: torch.device) -> dict[str, Any]:
    """fp32 and bf16-autocast training steps from the same weights on the same batch."""
    records: dict[str, Any] = {}
    grads: dict[str, Tensor] = {}
    data = batch.to(device)
    for name, dtype in (("fp32", None), ("bf16", torch.bfloat16)):
        copy_ = copy.deepcopy(module).to(device)
        step = TrainingStep(copy_, autocast=dtype)
        torch.manual_seed(0)
        _sync(device)
        start = time.perf_counter()
        loss = step.loss(data)
        loss.backward()
        grads[name] = _flat_grad(copy_)
        step.optimizer.step()
        _sync(device)
        finite_parameters = all(bool(torch.isfinite(p).all()) for p in copy_.parameters())
        records[name] = {
            "loss": float(loss.detach()),
            "seconds": time.perf_counter() - start,
            "finite": math.isfinite(float(loss.detach()))
            and bool(torch.isfinite(grads[name]).all())
            and finite_parameters,
        }
    loss_difference = abs(records["bf16"]["loss"] - records["fp32"]["loss"]) / max(abs(records["fp32"]["loss"]), 1e-12)
    cosine = float(F.cosine_similarity(grads["bf16"], grads["fp32"], dim=0))
    ok = (
        records["fp32"]["finite"]
        and records["bf16"]["finite"]
        and loss_difference <= TOLERANCE["bf16_loss"]
        and cosine >= TOLERANCE["bf16_cosine"]
    )
    return {"ok": ok, **records, "loss_relative_difference": loss_difference, "grad_cosine": cosine}


def memory_predictor(module: nn.Module, graphs: Sequence[Any]) -> tuple[Predictor, str]:
    """The memory model of ``module`` (on its device) and its name: the stored model of its paper configuration,
    else one fit now on ``graphs`` (see the module docstring)."""
    from gamdtp import memory_model

    found = memory_model.stored_model(module)
    if found is not None:
        model, where = found
        name = f"the stored model {Path(where).relative_to(ROOT)} (fit on {model.identity.get('device', '?')})"
    else:
        model = memory_model.fit_now(module, graphs)
        name = f"a model fit now on the check's {len(graphs)} scenes on {module.device.type}"
    return (lambda module, batch: memory_model.predicted_peak(model, module, batch)), name


def check_memory(
    module: nn.Module,
    graphs: Sequence[Any],
    batch_sizes: Sequence[int],
    repeats: int,
    device: torch.device,
    prediction: tuple[Predictor | None, str] | None,
    deadline: float,
) -> dict[str, Any]:
    """Step time (median of ``repeats``) and peak memory (fp32) per batch size against the prediction (see the
    module docstring); ``prediction``: a memory model and its name (``None``: :func:`memory_predictor`; a
    ``None`` model: the estimate)."""
    model = copy.deepcopy(module).to(device)
    predictor, predictor_name = memory_predictor(model, graphs) if prediction is None else prediction
    step = TrainingStep(model)
    singles = [Batch.from_data_list([graph]).to(device) for graph in graphs]
    step(singles[0])  # warm-up and the optimiser's state

    kept_alone = []
    for data in singles:  # each scene alone: the activations its forward and loss keep for the backward
        step.optimizer.zero_grad(set_to_none=True)  # the last step's gradients go before, not inside, the record
        kept_alone.append(kept_bytes(lambda data=data: step.loss(data), device))
    rows = []
    for size in batch_sizes:
        if time.perf_counter() > deadline:
            rows.append({"batch_size": size, "skipped": "time budget"})
            continue
        chosen = [graphs[i % len(graphs)] for i in range(size)]
        batch = Batch.from_data_list(chosen).to(device)
        row: dict[str, Any] = {"batch_size": size}
        estimate = sum(kept_alone[i % len(graphs)] for i in range(size))
        if predictor is not None:
            try:
                row["predicted_bytes"] = float(predictor(model, batch))
                row["prediction"] = predictor_name
            except Exception as error:  # noqa: BLE001 - the memory model's own failure is reported, not fatal
                row["prediction_error"] = " ".join(str(error).split())[:200]
        if "predicted_bytes" not in row:
            row["predicted_bytes"], row["prediction"] = float(estimate), "sum of kept bytes at batch 1"
        try:
            step(batch)  # warm-up at this size
            times = _times_ms(lambda: step(batch), repeats, device)
            memory = step_memory(step, batch)
        except torch.OutOfMemoryError:
            row["out_of_memory"] = True
            step.optimizer.zero_grad(set_to_none=True)
            if device.type == "cuda":
                torch.cuda.empty_cache()
            rows.append(row)
            continue
        row.update(
            step_ms=statistics.median(times),
            kept_bytes=memory.kept,
            peak_bytes=memory.peak,
            peak_over_predicted=memory.peak / row["predicted_bytes"] if row["predicted_bytes"] else None,
        )
        rows.append(row)
    measured = [row["peak_over_predicted"] for row in rows if row.get("peak_over_predicted") is not None]
    return {
        "ok": all(abs(ratio - 1) <= TOLERANCE["memory_ratio"] for ratio in measured),
        "state_bytes": step.state_bytes(),
        "prediction": predictor_name,
        "rows": rows,
    }


def check_compile(
    device: torch.device,
    mamba_kwargs: dict[str, Any],
    d_model: int,
    backend: str = "inductor",
    shape: tuple[int, int] = (512, 60),
    repeats: int = 10,
) -> dict[str, Any]:
    """``torch.compile`` (``backend``) of a Mamba2 layer (:func:`gamdtp.compile.compile_mamba_layers`) on ``shape``
    ``(rows, length)`` padded rows: the warm-up (first forward and backward, seconds), the steady state (median
    ms of ``repeats``) against eager, the outputs against eager."""
    from gamdtp.compile import compile_mamba_layers

    torch.manual_seed(0)
    eager = Mamba2(d_model, **mamba_kwargs).to(device)
    holder = nn.Sequential(copy.deepcopy(eager))
    compile_mamba_layers(holder, backend=backend)
    compiled = holder[0]
    rows, length = shape
    x = torch.randn(rows, length, d_model, device=device)
    mask = torch.arange(length, device=device) < torch.randint(1, length + 1, (rows, 1), device=device)

    def train_call(layer: nn.Module) -> Tensor:
        out = layer(x, mask)
        out.sum().backward()
        return out.detach()

    _sync(device)
    start = time.perf_counter()
    out_compiled = train_call(compiled)
    _sync(device)
    warmup = time.perf_counter() - start
    out_eager = train_call(eager)
    timings = {}
    for name, layer in (("eager", eager), ("compiled", compiled)):
        timings[name] = statistics.median(_times_ms(lambda: train_call(layer), repeats, device))
    error = relative_error(out_compiled, out_eager)
    return {
        "ok": error <= TOLERANCE["mamba2"],
        "warmup_s": warmup,
        "steady_ms": timings,
        "speedup": timings["eager"] / timings["compiled"],
        "relative_error_output": error,
    }


# --- the run ------------------------------------------------------------------------------------------------


def build_module(tiny: bool) -> nn.Module:
    """The paper's AV2 GAMDTPModule: the ``model.init_args`` of ``configs/av2.yaml`` (over the module's defaults,
    as ``gamdtp fit`` reads them, with the linked ``data`` keys) and dropout 0; ``tiny``: with
    ``configs/cpu_tiny.yaml`` layered on top and 10 + 10 steps."""
    import yaml

    from gamdtp.model import GAMDTPModule

    options: dict[str, Any] = {}
    data: dict[str, Any] = {}
    for name in ("av2.yaml", "cpu_tiny.yaml") if tiny else ("av2.yaml",):
        config = yaml.safe_load((ROOT / "configs" / name).read_text())
        options.update(config.get("model", {}).get("init_args", {}))
        data.update(config.get("data", {}))
    if tiny:
        data["num_historical_steps"], data["num_future_steps"] = TINY_STEPS
    linked = {key: data[key] for key in ("dataset", "num_historical_steps", "num_future_steps")}
    torch.manual_seed(0)
    return GAMDTPModule(**{**options, **linked, "dropout": 0.0})


def scene_graphs(tiny: bool, data_root: Path | None, count: int) -> tuple[list[Any], str]:
    """Graphs with targets: uniform scenes (``tiny``), the real AV2 scenes of ``data_root``, or ``count``
    generated AV2 scenes."""
    from benchmarks.common import synthetic_scenarios, uniform_scene

    target = TargetBuilder(2)
    if tiny:
        h, f = TINY_STEPS
        raws = [uniform_scene(3 + i, 4, h, 40.0, f, seed=i) for i in range(2)]
        return [target(build_graph(raw)) for raw in raws], "uniform scenes (benchmarks.common.uniform_scene)"
    if data_root is not None:
        from datamodules.readers.av2 import read_av2_scenario

        folders = [p for split in ("train", "val") for p in sorted((data_root / split).glob("*")) if p.is_dir()]
        if not folders:
            raise SystemExit(f"gpu_check: --data-root {data_root} has no train/ or val/ scenario folder")
        raws = [read_av2_scenario(folder, split="train") for folder in folders[:count]]
        return [target(build_graph(raw)) for raw in raws], f"real AV2 scenes of {data_root}"
    try:
        raws = synthetic_scenarios(count)
    except ImportError as error:  # the AV2 writer's parquet extra is missing: uniform scenes of AV2's steps
        raws = [uniform_scene(20 + 2 * i, 80, 50, 150.0, 60, seed=i) for i in range(count)]
        return [
            target(build_graph(raw)) for raw in raws
        ], f"uniform AV2-sized scenes (no AV2 writer: {' '.join(str(error).split())[:120]})"
    return [target(build_graph(raw)) for raw in raws], "generated AV2 scenes (datamodules.synthetic)"


def summary_line(name: str, record: dict[str, Any]) -> str:
    status = "skipped" if record.get("ok") is None else ("ok" if record["ok"] else "FAILED")
    details = {
        "ssd_scan": lambda r: f"worst relative error {max(r['relative_errors'].values()):.2e}",
        "mamba2": lambda r: (
            f"output {r['relative_error_output']:.2e}, grads {max(r['relative_error_grads'].values()):.2e} ({r['scan']})"
        ),
        "train_step": lambda r: (
            f"loss fp32 {r['fp32']['loss']:.4f} bf16 {r['bf16']['loss']:.4f}, grad cosine {r['grad_cosine']:.4f}"
        ),
        "memory": lambda r: "; ".join(_memory_cell(row) for row in r["rows"]),
        "compile": lambda r: (
            f"warm-up {r['warmup_s']:.1f} s, eager {r['steady_ms']['eager']:.2f} ms, compiled "
            f"{r['steady_ms']['compiled']:.2f} ms ({r['speedup']:.2f}x)"
        ),
    }
    if "error" in record:
        detail = record["error"]
    elif "skipped" in record:
        detail = record["skipped"]
    else:
        detail = details[name](record)
    return f"{name:<11} {status:<8} {detail}"


def _memory_cell(row: dict[str, Any]) -> str:
    if "skipped" in row:
        return f"batch {row['batch_size']}: skipped ({row['skipped']})"
    if row.get("out_of_memory"):
        return f"batch {row['batch_size']}: out of memory (predicted {row['predicted_bytes'] / 2**30:.2f} GiB)"
    return (
        f"batch {row['batch_size']}: {row['step_ms']:.0f} ms, peak {row['peak_bytes'] / 2**30:.2f} GiB / predicted "
        f"{row['predicted_bytes'] / 2**30:.2f} GiB"
    )


def main(argv: Sequence[str] | None = None, predictor: Predictor | None = None) -> int:
    """Run the checks; ``predictor``: a memory model to compare with (default :func:`memory_predictor`)."""
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--out", type=Path, required=True, help="folder for gpu_check.json")
    parser.add_argument("--device", default="cuda", help="cuda (default) or cpu")
    parser.add_argument("--tiny", action="store_true", help="the tiny model on small scenes (the CPU test path)")
    parser.add_argument("--data-root", type=Path, default=None, help="an Argoverse 2 folder (train/, val/)")
    parser.add_argument("--batch-sizes", default=None, help="comma-separated (default 2,8,32; --tiny 2)")
    parser.add_argument("--repeats", type=int, default=None, help="timed steps per batch size (default 3; --tiny 1)")
    parser.add_argument("--budget-s", type=float, default=450.0, help="no check starts after this (default 450 s)")
    parser.add_argument("--only", default=None, help=f"comma-separated subset of {','.join(CHECKS)}")
    parser.add_argument(
        "--estimate", action="store_true", help="compare with the kept bytes at batch 1, not the memory model"
    )
    args = parser.parse_args(argv)
    start = time.perf_counter()
    deadline = start + args.budget_s
    device = torch.device(args.device)
    if device.type == "cuda" and not torch.cuda.is_available():
        parser.error(f"--device {args.device}: CUDA is not available here (use --device cpu for the CPU path)")
    sizes = [int(s) for s in (args.batch_sizes or ("2" if args.tiny else "2,8,32")).split(",")]
    only = CHECKS if args.only is None else tuple(args.only.split(","))
    unknown = sorted(set(only) - set(CHECKS))
    if unknown:
        parser.error(f"--only: unknown check(s) {unknown}; choose from {', '.join(CHECKS)}")
    prediction: tuple[Predictor | None, str] | None = None  # the memory model of the module on the device
    if args.estimate:
        prediction = None, "--estimate: the sum of the batch's scenes' kept bytes at batch 1"
    elif predictor is not None:
        prediction = predictor, getattr(predictor, "__qualname__", "the given predictor")
    report: dict[str, Any] = {
        "schema": SCHEMA,
        "device": torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu",
        "torch": torch.__version__,
        "tiny": args.tiny,
        "tf32": {"matmul": torch.backends.cuda.matmul.allow_tf32, "cudnn": torch.backends.cudnn.allow_tf32},
        "checks": {},
    }
    out = args.out / "gpu_check.json"
    args.out.mkdir(parents=True, exist_ok=True)
    module = build_module(args.tiny)
    net = module.net
    mamba = next(layer for layer in net.modules() if isinstance(layer, Mamba2))
    mamba_kwargs = {"d_state": mamba.d_state, "head_dim": mamba.head_dim, "expand": mamba.d_inner // mamba.d_model}
    repeats = args.repeats if args.repeats is not None else (1 if args.tiny else 3)
    report["network"] = {"hidden_dim": net.config.hidden_dim, "mamba": mamba_kwargs}
    graphs: list[Any] = []
    if {"train_step", "memory"} & set(only):
        graphs, report["scenes"] = scene_graphs(args.tiny, args.data_root, count=min(max(sizes), 8))
    runs: dict[str, Callable[[], dict[str, Any]]] = {
        "ssd_scan": lambda: check_ssd_scan(device, args.tiny),
        "mamba2": lambda: check_mamba2(device, mamba_kwargs, mamba.d_model, args.tiny),
        "train_step": lambda: check_train_step(module, Batch.from_data_list(graphs[:2]), device),
        "memory": lambda: check_memory(module, graphs, sizes, repeats, device, prediction, deadline),
        "compile": lambda: (
            check_compile(device, mamba_kwargs, mamba.d_model)
            if device.type == "cuda"
            else {"ok": None, "skipped": "CUDA only"}
        ),
    }
    for name in CHECKS:
        if name not in only:
            continue
        began = time.perf_counter()
        if began > deadline:
            record: dict[str, Any] = {"ok": None, "skipped": "time budget"}
        else:
            try:
                record = runs[name]()
            except Exception as error:  # noqa: BLE001 - a crashing check is a failed check, the others still run
                record = {"ok": False, "error": f"{type(error).__name__}: {' '.join(str(error).split())[:300]}"}
        record["seconds"] = time.perf_counter() - began
        report["checks"][name] = record
        report["seconds"] = time.perf_counter() - start
        out.write_text(json.dumps(report, indent=1) + "\n")
        print(summary_line(name, record), flush=True)
    failed = [name for name, record in report["checks"].items() if record.get("ok") is False]
    print(
        f"gpu_check: {len(report['checks']) - len(failed)} of {len(report['checks'])} checks passed or skipped "
        f"in {report['seconds']:.0f} s on {report['device']}; wrote {out}"
    )
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
