"""Golden-number regression tests: tiny seeded models must reproduce the numbers in ``tests/golden/golden_v1.pt``.

The numbers (denoiser output, ProDMP decode, ``MPDLoss``, ``MPDTeacher`` and ``FRMDActor`` DETERMINISTIC
chunks, ``ConsistencyModel`` output and ``ConsistencyDistillationLoss``; the list is in
``tests/golden/make_golden.py``) are recomputed by the same code that wrote them, so any change of the
initialisation, the sigma embedding, the ProDMP basis, the preconditioning, the samplers or the loss formulas
fails here, even when every property test still passes.

How to regenerate::

    .venv/bin/python tests/golden/make_golden.py

When that is legitimate: only for an *intentional* numerical change (e.g. a new init or basis scaling, a fixed
sampler bug), stated in the commit message together with the regenerated file. An unexplained failure is a
regression to find, not a file to regenerate. A change of the parameter layout also changes ``init_stats``.

Tolerance: ``atol = rtol = 1e-5`` on float32 CPU results, computed with one thread. The stored values are
O(0.1-10) and float32 has eps ~1.2e-7; what legitimately moves them is the op order of the CPU kernels
(GEMM blocking, SIMD width, reduction order), accumulated over up to 10 sequential denoiser calls of the
sampler. Measured on this machine (AVX-512) by forcing other kernels with ``ATEN_CPU_CAPABILITY``: AVX2
kernels move the numbers by at most 0.15 of the tolerance, scalar (``default``) kernels by 0.2. Real changes
fail by a wide margin: a 0.1 % change of the sigma-embedding frequencies, of ``c_noise``, of the ProDMP RBF
widths or of its gain alpha, a 0.5 % change of the init std, a 1 % change of the consistency beta or of the
log-logistic location, or ``dpmpp_2m`` replaced by Euler each break at least 2 entries by >= 3x the tolerance.
ProDMP velocities are stored times dt: raw ones reach ~200 and are sums of cancelling terms whose float32
error is absolute (~5e-5 with scalar kernels), not relative.
"""

import importlib.util
from pathlib import Path

import pytest
import torch

_GOLDEN_DIR = Path(__file__).with_name("golden")
ATOL = RTOL = 1e-5


def _load_maker():
    spec = importlib.util.spec_from_file_location("_frmd_make_golden", _GOLDEN_DIR / "make_golden.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


mg = _load_maker()


@pytest.fixture(scope="module")
def stored():
    tensors, payload = mg.load_golden()
    return tensors


@pytest.fixture(scope="module")
def fresh():
    return mg.compute_golden()


def test_golden_file_is_small_and_consistent(stored):
    assert mg.GOLDEN_FILE.stat().st_size < 32_000
    assert all(torch.isfinite(v).all() for v in stored.values())
    assert stored["init_stats"].shape[1] == 2  # (num parameters, [sum, sum of squares])


# test id -> name prefixes of its golden entries (one test per module under test, for readable failures)
GROUPS = {"init_weights": ("init_stats",), "prodmp_decoder": ("decoder_",), "denoiser": ("denoiser_",),
          "mpd_loss": ("mpd_loss/",), "teacher": ("teacher_",), "consistency_model": ("cm_out",),
          "frmd_actor": ("actor_chunk",), "cd_loss": ("cd_loss/", "cd_loss_heun_k/"),
          "cd_loss_all_levels": ("cd_loss_all/", "cd_loss_all_heun_k/")}


def _names(golden: dict, group: str) -> list[str]:
    return sorted(k for k in golden if k.startswith(GROUPS[group]))


def test_every_golden_entry_is_checked(stored, fresh):
    assert sorted(stored) == sorted(fresh), "the set of golden outputs changed: regenerate (see the docstring)"
    assert sorted(stored) == sorted(k for g in GROUPS for k in _names(stored, g))


@pytest.mark.parametrize("group", list(GROUPS))
def test_matches_golden(stored, fresh, group):
    names = _names(stored, group)
    assert names, f"no golden entries for {group!r}"
    for name in names:
        assert fresh[name].shape == stored[name].shape, name
        torch.testing.assert_close(fresh[name], stored[name], atol=ATOL, rtol=RTOL,
                                   msg=lambda m, name=name: f"golden {name!r} changed (regenerate only for an "
                                                            f"intentional numerical change):\n{m}")


def test_recompute_is_deterministic(fresh):
    """Same seeds, same numbers: the weights are rebuilt from torch.manual_seed, not from leftover RNG state."""
    torch.randn(17)  # disturb the global RNG; compute_golden must not depend on it
    again = mg.compute_golden(include_student=False)
    for name, value in again.items():
        assert torch.equal(value, fresh[name]), name
