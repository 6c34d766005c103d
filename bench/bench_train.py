"""Dead-zone training throughput of the paper array: batched streams vs a one-network-at-a-time loop.

Prints network-sample updates per second (one dead-zone update of one network from one sample counts
as one) for the whole ``predictor_array_paper`` (H_p = 3, six outputs, n = 7: G = 18 networks):

* **loop**: the baseline a direct transcription of the paper gives: per sample, per network, run that
  one network (``member.step`` on its group) and apply the same kernel
  (:func:`~hcdrnn.optim.dead_zone_update`) to its weights alone (G = 1, B = 1);
* **batched**: :func:`~hcdrnn.optim.dead_zone_array_epoch` over ``B`` independent streams, one kernel
  call per time step for all 18 networks and ``B`` samples (what ``[train] streams = B`` runs);

and the ratio. One thread (``torch.set_num_threads(1)``) unless ``--threads`` says otherwise.

    python bench/bench_train.py [--streams 1 32 128] [--steps 200] [--loop-samples 40]
"""

from __future__ import annotations

import time

import torch

from hcdrnn.errors import ArgumentParser, HcdrnnError, positive, report
from hcdrnn.models import Windows, build_model
from hcdrnn.optim import DeadZone, dead_zone_array_epoch, dead_zone_params
from hcdrnn.optim.dead_zone import DeadZoneDeltas, DeadZoneTrace, DeadZoneWeights, dead_zone_update

RATES = dict(lr_out=0.01, lr_in=0.01, lr_ctx=0.01, lr_delta=1e-6)


def random_windows(array, batch: int, steps: int, seed: int = 0) -> Windows:
    """Windows ``(B, T, …)`` of unit-size poses and forces (the cost does not depend on the values)."""
    cfg = array.config
    g = torch.Generator().manual_seed(seed)
    r = lambda *s: 0.5 * torch.randn(batch, steps, *s, generator=g)  # noqa: E731
    return Windows(r(cfg.n_y, cfg.n_outputs), r(cfg.n_u - 1, cfg.n_forces), r(cfg.hp, cfg.n_forces), r(cfg.hp, cfg.n_outputs))


@torch.no_grad()
def loop_baseline(array, windows: Windows, delta_init: float = 1e-4) -> int:
    """One stream, one network at a time; returns the number of network-sample updates."""
    cfg, member = array.config, array.member
    n_out, hp = cfg.n_outputs, cfg.hp
    G = hp * n_out
    states = [member.initial_state((1,), slice(g, g + 1)) for g in range(G)]
    deltas = [
        DeadZoneDeltas(torch.full((1,), delta_init), torch.full((1,), delta_init), torch.full((1, member.config.hidden), delta_init))
        for _ in range(G)
    ]
    updates = 0
    for t in range(windows.forces.shape[1]):
        w = Windows(*(x[:, t] for x in windows))  # (1, …)
        ypast, useq = array._normalised_history(w.pose_hist, w.force_hist, w.forces)
        target = (w.target - array.pose_mean) / array.pose_scale  # (1, H_p, n_out)
        for k in range(hp):
            x_level = array._level_inputs(ypast, useq, k)  # (1, n_out, m)
            extrap = array._extrapolate(ypast)  # (1, n_out)
            preds = []
            for j in range(n_out):
                g = k * n_out + j
                sl = slice(g, g + 1)
                x = x_level[:, j : j + 1]  # (1, 1, m)
                before = states[g]
                out, after = member.step(x, before, sl)  # (1, 1)
                pred = extrap[:, j : j + 1] + array.target_scale[j] * out
                e = (target[:, k, j : j + 1] - pred) / array.target_scale[j]  # (1, 1)
                trace = DeadZoneTrace.from_step(e, x, before, after)
                wts, deltas[g] = dead_zone_update(
                    DeadZoneWeights(member.w_in[sl], member.w_ctx[sl], member.w_out[sl]), deltas[g], trace, **RATES
                )
                member.w_in[sl], member.w_ctx[sl], member.w_out[sl] = wts
                states[g] = after
                preds.append(pred)
                updates += 1
            ypast = torch.cat([ypast, torch.cat(preds, -1).unsqueeze(-2)], dim=-2)
    return updates


def main(argv: list[str] | None = None) -> int:
    p = ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--streams", type=positive(int), nargs="+", default=[1, 32, 64, 128])
    p.add_argument("--steps", type=positive(int), default=200, help="time steps of the batched runs")
    p.add_argument("--loop-samples", type=positive(int), default=40, help="samples of the loop baseline")
    p.add_argument("--threads", type=positive(int), default=1)
    p.add_argument("--repeats", type=positive(int), default=3, help="best of this many runs")
    args = p.parse_args(argv)
    try:
        bench(args)
    except HcdrnnError as exc:
        return report(exc)
    return 0


def bench(args) -> None:
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    array = build_model("predictor_array_paper")
    G = array.config.hp * array.config.n_outputs
    print(f"predictor_array_paper: G = {G} networks (H_p={array.config.hp}, n_out={array.config.n_outputs}, "
          f"n={array.member.config.hidden}, m={array.config.n_inputs}), torch {torch.__version__}, {args.threads} thread(s)")

    w = random_windows(array, 1, args.loop_samples)
    loop_baseline(array, Windows(*(x[:, :2] for x in w)))  # warm-up
    best = float("inf")
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        n = loop_baseline(array, w)
        best = min(best, time.perf_counter() - t0)
    loop_rate = n / best
    print(f"{'loop (1 network, 1 sample at a time)':<40} {loop_rate:>12,.0f} network-sample updates/s")

    for b in args.streams:
        optimizer = DeadZone(dead_zone_params(array.member))
        w = random_windows(array, b, args.steps, seed=b)
        dead_zone_array_epoch(array, optimizer, Windows(*(x[:, :3] for x in w)))  # warm-up
        best = float("inf")
        for _ in range(args.repeats):
            t0 = time.perf_counter()
            dead_zone_array_epoch(array, optimizer, w)
            best = min(best, time.perf_counter() - t0)
        rate = G * b * args.steps / best
        print(f"{f'batched, B = {b} streams':<40} {rate:>12,.0f} network-sample updates/s"
              f"  ({best / args.steps * 1e3:.2f} ms/step, {rate / loop_rate:,.1f}x loop)")


if __name__ == "__main__":
    raise SystemExit(main())
