"""Regenerate the figures of docs/prodmp.md: ``python docs/make_prodmp_figures.py``."""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from torchrl_frmd.prodmp import ProDMPDecoder  # noqa: E402

OUT = Path(__file__).parent / "img"


def main() -> None:
    OUT.mkdir(exist_ok=True)
    dec = ProDMPDecoder(num_dof=1, num_basis=12, dt=0.0125, auto_scale_basis=True, dtype=torch.float64)
    s = dec.grid_s
    keep = s <= 1.5
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.6))
    for i in range(dec.num_basis):
        axes[0].plot(s[keep] * dec.tau, dec.grid_pos_w[keep, i], lw=1)
    axes[0].plot(s[keep] * dec.tau, 1 - (1 + dec.alpha * s[keep] / 2) * torch.exp(-dec.alpha * s[keep] / 2), "k--",
                 lw=2, label="goal column")
    axes[0].axvline(dec.traj_steps * dec.dt, color="grey", lw=0.8)
    axes[0].set(title="auto-scaled position basis (N=12, tau=0.15 s)", xlabel="time after t0 [s]")
    axes[0].legend(loc="lower right")

    torch.manual_seed(3)
    params = torch.randn(1, 1, 13, dtype=torch.float64).cumsum(-1) * 0.15  # a smooth-ish weight profile
    y0, dy0 = torch.tensor([[0.2]], dtype=torch.float64), torch.tensor([[4.0]], dtype=torch.float64)
    fine = torch.linspace(0, dec.traj_steps * dec.dt, 200, dtype=torch.float64)
    pos_f, _ = dec.decode_at(fine, params, y0, dy0)
    pos = dec(params, y0, dy0)
    axes[1].plot(fine, pos_f[0, :, 0], label="decode_at (fine)")
    axes[1].plot(dec.times, pos[0, :, 0], "o", label="chunk: 12 actions at dt..12dt")
    axes[1].plot([0], y0[0], "ks", label="y0 (previous action)")
    tangent = torch.tensor([0.0, 0.01], dtype=torch.float64)
    axes[1].plot(tangent, y0[0, 0] + dy0[0, 0] * tangent, "k:", label="initial velocity")
    axes[1].set(title="a decoded chunk meets y0 and dy0", xlabel="time after t0 [s]")
    axes[1].legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(OUT / "prodmp_basis_and_chunk.png", dpi=90)
    print(f"wrote {OUT / 'prodmp_basis_and_chunk.png'}")


if __name__ == "__main__":
    main()
