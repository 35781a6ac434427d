"""Regenerate the golden numbers of ``tests/test_golden.py``: ``python tests/golden/make_golden.py``.

Every quantity is computed by :func:`compute_golden` from tiny seeded models (an ``MPDDenoiser`` with one
32-wide transformer layer, S = 39 Meta-World-sized observations, D = 4, H = 12, dt = 0.0125) on fixed seeded
inputs, on CPU in float32 with one thread. The test recomputes the same dict and compares it with the stored
file; this script only writes it (atomically: temp file + ``os.replace``).

Regenerate only for an *intentional* numerical change (a new init, basis, embedding, sampler, loss
formula...), and say so in the commit message; then bump ``GOLDEN_FILE`` to a new version if old numbers
should be kept for reference. Never regenerate to make an unexplained failure go away.

What is stored (all float32 tensors unless noted):

* ``init_stats``: (P, 2) sum and sum of squares of every parameter of the freshly seeded denoiser (catches
  a change of ``MPDDenoiser._init_weights`` or of the parameter layout);
* ``decoder_traj``/``decoder_vel_dt``: ProDMP decode (Eqs. 2-3) of fixed params with non-zero init conditions
  (velocities times dt);
* ``denoiser_traj``/``denoiser_params``: the denoiser (perturbed weights, see :func:`_spread`) at sigmas
  spanning [0.05, 10];
* ``mpd_loss/<key>``: ``MPDLoss`` outputs (loss + diagnostics) for a fixed batch and ``torch.manual_seed``;
* ``teacher_chunk``/``teacher_params``: ``MPDTeacher`` DETERMINISTIC chunk (non-identity normaliser,
  dpmpp_2m, 10 steps), and ``teacher_chunk_heun_karras`` for heun + karras (policies with ``clip=False``:
  clipping to the demo range would hide changes of the saturated entries);
* ``cm_out``: ``ConsistencyModel`` output at several sigmas; ``actor_chunk_1``/``actor_chunk_2``:
  ``FRMDActor`` DETERMINISTIC chunks with 1 and 2 steps;
* ``cd_loss/<key>``, ``cd_loss_heun_k/<key>``: ``ConsistencyDistillationLoss`` outputs with Eq. 12's level draw
  (``levels="eq12"``; Euler/one-step/l2/uniform, and Heun/k-step/pseudo-Huber/iCT weighting) for a fixed batch and
  ``torch.manual_seed``; ``cd_loss_all/<key>``, ``cd_loss_all_heun_k/<key>``: the default draw (``levels="all"``),
  Euler/one-step and Heun/k-step.
"""

from __future__ import annotations

import copy
import os
import sys
import tempfile
import warnings
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.envs.utils import ExplorationType, set_exploration_type

GOLDEN_FILE = Path(__file__).with_name("golden_v1.pt")
S, D, H, M, DT, B = 39, 4, 12, 3, 0.0125, 4
NET_KWARGS = dict(dt=DT, n_layers=1, d_model=32, n_heads=2, dropout_attn=0.0)
SIGMAS = (0.05, 0.5, 2.0, 10.0)  # one per batch row


def _gen(seed: int) -> torch.Generator:
    return torch.Generator().manual_seed(seed)


def _spread(net: torch.nn.Module, seed: int, scale: float = 0.08) -> None:
    """Add seeded N(0, scale^2) to every weight so that the tiny net's outputs are O(1) and depend visibly on
    every input path (the N(0, 0.02) init alone leaves the sigma token's effect near float32 noise)."""
    g = _gen(seed)
    with torch.no_grad():
        for p in net.parameters():
            p.add_(scale * torch.randn(p.shape, generator=g))


def build_denoiser():
    """The seeded tiny MPDDenoiser (weights from ``torch.manual_seed(0)`` then :func:`_spread`)."""
    from torchrl_frmd.networks import MPDDenoiser

    torch.manual_seed(0)
    net = MPDDenoiser(S, D, **NET_KWARGS)
    init_stats = torch.stack([torch.stack([p.detach().sum(), p.detach().pow(2).sum()]) for p in net.parameters()])
    _spread(net, 1)
    # The sigma token is one of 2 + m memory tokens and c_noise = ln(sigma)/4 spans only [-0.75, 0.58]: a
    # stronger sigma MLP makes the outputs depend on the sigma embedding well above the test tolerance.
    _spread(net.sigma_emb, 11, scale=0.4)
    return net, init_stats  # (P, 2)


def build_normalizer():
    from torchrl_frmd.normalize import Normalizer

    g = _gen(2)
    return Normalizer(torch.randn(S, generator=g), torch.rand(S, generator=g) + 0.5,
                      torch.tensor([-1.0, -2.0, 0.0, -0.5]), torch.tensor([1.0, 0.5, 3.0, 0.5]))


def normalized_batch(seed: int = 3) -> TensorDict:
    """A dataset-like batch in normalised space (the losses' input)."""
    g = _gen(seed)
    return TensorDict({"observation": torch.randn(B, M, S, generator=g),
                       "action_chunk": torch.rand(B, H, D, generator=g) * 2 - 1,
                       "action_is_pad": torch.zeros(B, H, dtype=torch.bool),
                       ("mp", "init_pos"): torch.rand(B, D, generator=g) * 2 - 1,
                       ("mp", "init_vel"): torch.randn(B, D, generator=g) * 5}, [B])


def env_td(seed: int = 4) -> TensorDict:
    """A raw env tensordict (the policies' input); rows have 0, 1, 2 and 2 previous actions."""
    g = _gen(seed)
    norm = build_normalizer()
    lo, hi = norm.action_min, norm.action_max
    return TensorDict({"observation": torch.randn(B, M, S, generator=g) * 2,
                       ("mp", "prev_action"): lo + (hi - lo) * torch.rand(B, 2, D, generator=g),
                       ("mp", "num_prev"): torch.tensor([[0], [1], [2], [2]])}, [B])


def _loss_values(prefix: str, out: TensorDict) -> dict[str, torch.Tensor]:
    """``{"prefix/key": scalar}`` for every output of a loss module (losses and diagnostics)."""
    return {f"{prefix}/{k}": out[k].detach().float().reshape(()) for k in out.keys()}


def compute_golden(include_student: bool = True) -> dict[str, torch.Tensor]:
    """All golden quantities (CPU, float32, one thread; restores the thread count and RNG state)."""
    from torchrl_frmd.losses import MPDLoss
    from torchrl_frmd.teacher import MPDTeacher

    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    try:
        with torch.random.fork_rng(devices=[]):
            out: dict[str, torch.Tensor] = {}
            net, out["init_stats"] = build_denoiser()
            net.eval()
            batch = normalized_batch()
            y0, dy0 = batch["mp", "init_pos"], batch["mp", "init_vel"]  # (B, D)

            # ProDMP decoder alone (Eqs. 2-3 of FRMD) on fixed params
            params = torch.randn(B, D, net.num_basis + 1, generator=_gen(5))  # (B, D, N+1)
            pos, vel = net.decoder.decode(params, y0, dy0)  # (B, H, D) each
            # velocities times dt (the per-step change, O(1)): raw velocities reach ~200 here and are sums of
            # terms that cancel, so their float32 error is ~1e-5 in absolute terms
            out["decoder_traj"], out["decoder_vel_dt"] = pos, vel * DT

            # denoiser forward
            x = torch.randn(B, H, D, generator=_gen(6)) * torch.tensor(SIGMAS).view(B, 1, 1)  # (B, H, D)
            sigma = torch.tensor(SIGMAS).view(B, 1, 1)
            with torch.no_grad():
                out["denoiser_traj"], out["denoiser_params"] = net(x, sigma, batch["observation"], y0, dy0)

            # MPDLoss (global RNG draws sigma and eps)
            loss = MPDLoss(net)
            torch.manual_seed(7)
            out.update(_loss_values("mpd_loss", loss(batch.clone())))

            # MPDTeacher, DETERMINISTIC with the zero initial latent (pinned: the numbers predate the fixed latent)
            norm = build_normalizer()
            td = env_td()
            with set_exploration_type(ExplorationType.DETERMINISTIC):
                teacher = MPDTeacher(net, norm, dt=DT, num_steps=10, sampler="dpmpp_2m",
                                     clip=False).set_deterministic_latent("zero")
                res = teacher(td.clone())
                out["teacher_chunk"], out["teacher_params"] = res["action_chunk"], res["mp", "params"]
                teacher.configure(sampler="heun", schedule="karras", num_steps=5)
                out["teacher_chunk_heun_karras"] = teacher(td.clone())["action_chunk"]

            if include_student:
                out.update(_student_golden(net, norm, batch, td, x, sigma))
        return out
    finally:
        torch.set_num_threads(threads)


def _student_golden(net, norm, batch, td, x, sigma) -> dict[str, torch.Tensor]:
    from torchrl_frmd.actor import ConsistencyModel, FRMDActor
    from torchrl_frmd.losses import ConsistencyDistillationLoss

    out = {}
    student_net = copy.deepcopy(net)
    _spread(student_net, 8, scale=0.05)  # a student that has moved away from the teacher
    cm = ConsistencyModel(student_net, sigma_min=0.05, sigma_max=10.0, beta=10.0, gamma=0.5).eval()
    y0, dy0 = batch["mp", "init_pos"], batch["mp", "init_vel"]
    with torch.no_grad():
        out["cm_out"], _ = cm(x, sigma, batch["observation"], y0, dy0)  # (B, H, D)
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        for k in (1, 2):
            actor = FRMDActor(cm, norm, DT, num_steps=k, clip=False).set_deterministic_latent("zero")
            out[f"actor_chunk_{k}"] = actor(td.clone())["action_chunk"]
    for name, kwargs in (("cd_loss", dict(levels="eq12")),
                         ("cd_loss_heun_k", dict(levels="eq12", solver="heun", teacher_steps="k",
                                                 metric="pseudo_huber", weighting="ict")),
                         ("cd_loss_all", {}),
                         ("cd_loss_all_heun_k", dict(solver="heun", teacher_steps="k"))):
        with warnings.catch_warnings():  # "no target network updater": none is needed for one forward
            warnings.simplefilter("ignore", UserWarning)
            loss = ConsistencyDistillationLoss(copy.deepcopy(cm).train(), net, num_scales=10, skip=2, **kwargs)
            torch.manual_seed(9)
            out.update(_loss_values(name, loss(batch.clone())))
    return out


def pack(golden: dict[str, torch.Tensor]) -> dict:
    """One flat float32 tensor + names and shapes (a small file: one storage instead of ~30)."""
    names = sorted(golden)
    flat = torch.cat([golden[k].detach().float().reshape(-1) for k in names]).clone()
    return {"format_version": 1, "torch_version": str(torch.__version__), "names": names,
            "shapes": [list(golden[k].shape) for k in names], "flat": flat}


def unpack(payload: dict) -> dict[str, torch.Tensor]:
    """Inverse of :func:`pack`."""
    out, offset = {}, 0
    for name, shape in zip(payload["names"], payload["shapes"]):
        n = int(torch.Size(shape).numel())
        out[name] = payload["flat"][offset:offset + n].reshape(shape)
        offset += n
    if offset != payload["flat"].numel():
        raise ValueError(f"corrupt golden file: {payload['flat'].numel()} values for {offset} expected")
    return out


def load_golden(path: str | os.PathLike = GOLDEN_FILE) -> tuple[dict[str, torch.Tensor], dict]:
    """``(tensors, payload)`` of a golden file written by :func:`main`."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    return unpack(payload), payload


def main() -> int:
    payload = pack(compute_golden())
    GOLDEN_FILE.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=GOLDEN_FILE.parent, suffix=".tmp")
    os.close(fd)
    try:
        torch.save(payload, tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, GOLDEN_FILE)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    print(f"wrote {GOLDEN_FILE} ({GOLDEN_FILE.stat().st_size} bytes, {payload['flat'].numel()} values, "
          f"torch {payload['torch_version']}):")
    for name, shape in zip(payload["names"], payload["shapes"]):
        print(f"  {name} {tuple(shape)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
