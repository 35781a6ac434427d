"""ProDMP decoding speed: the batched closed form against a loop-based reference, in one process.

Run: ``python benchmarks/bench_prodmp.py [--threads 2] [--iters 300]``

Decodes D=7, H=12, N=12 chunks at batch 1 and 256 and prints median times of: positions, positions +
velocities, and a position forward + backward. The loop reference evaluates the same closed form (Eq. 2-3
of ``torchrl_frmd/prodmp.py``) one sample and one DoF at a time, which is how a naive port decodes.
Target (issue 2): batch-256 decode + velocities < 1 ms on a 2-core CPU, >= 5x faster than the reference.
"""

from __future__ import annotations

import argparse
import platform
import statistics
import time

import torch

from torchrl_frmd.prodmp import ProDMPDecoder


def loop_decode(dec: ProDMPDecoder, params, y0, dy0):
    """Reference: per-sample, per-DoF matrix-vector products (same maths, no batching)."""
    w_all, g_all = dec._split(params)
    pos = torch.empty(params.shape[0], dec.traj_steps, dec.num_dof)
    vel = torch.empty_like(pos)
    for b in range(params.shape[0]):
        for d in range(dec.num_dof):
            w, g = w_all[b, d], g_all[b, d]
            pos[b, :, d] = dec.pos_w @ w + dec.pos_g * g + dec.pos_v0 * dy0[b, d] + y0[b, d]
            vel[b, :, d] = dec.vel_w @ w + dec.vel_g * g + dec.vel_v0 * dy0[b, d]
    return pos, vel


def median_ms(fn, iters: int, warmup: int = 30) -> float:
    for _ in range(warmup):
        fn()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times) * 1e3


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=2, help="torch intra-op threads")
    parser.add_argument("--iters", type=int, default=300, help="timed calls per measurement")
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    dec = ProDMPDecoder(num_dof=7, num_basis=12, dt=0.0125, auto_scale_basis=True)
    cpu = platform.processor() or platform.machine()
    print(f"# bench_prodmp  torch {torch.__version__}  threads={args.threads}  {cpu}")
    print("| batch | positions (ms) | pos + vel (ms) | pos fwd+bwd (ms) | loop ref pos + vel (ms) | speed-up |")
    print("|---|---|---|---|---|---|")
    for batch in (1, 256):
        params = torch.randn(batch, 7, 13)
        y0, dy0 = torch.randn(batch, 7), torch.randn(batch, 7)
        p_req = params.clone().requires_grad_(True)
        with torch.no_grad():
            t_pos = median_ms(lambda: dec(params, y0, dy0), args.iters)
            t_both = median_ms(lambda: dec.decode(params, y0, dy0), args.iters)
            ref_iters = max(10, args.iters // (10 if batch > 1 else 1))
            t_loop = median_ms(lambda: loop_decode(dec, params, y0, dy0), ref_iters, warmup=3)
            ref, fast = loop_decode(dec, params, y0, dy0), dec.decode(params, y0, dy0)
            assert all(torch.allclose(a, b, atol=1e-4) for a, b in zip(ref, fast)), "reference disagrees"

        def fwd_bwd():
            p_req.grad = None
            dec(p_req, y0, dy0).square().sum().backward()

        t_bwd = median_ms(fwd_bwd, args.iters)
        print(f"| {batch} | {t_pos:.4f} | {t_both:.4f} | {t_bwd:.4f} | {t_loop:.3f} | {t_loop / t_both:.0f}x |")


if __name__ == "__main__":
    main()
