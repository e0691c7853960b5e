"""The kernel's interface: parameters by name, one output layout, keyword results, leaf flags."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

import castigliano as cg
from castigliano import _flags
from castigliano.estimators import _kernel as K
from castigliano.exo2d import weight_shift
from castigliano.results import Estimate, EstimateLabels


def test_kernel_parameters_land_at_their_indices() -> None:
    ints, floats = K.kernel_parameters(
        n_base=3, wrench_dim=3, method=K.METHOD_ENERGY, max_iter=50, warm_start=True, use_start=False,
        i_fz=1, i_my=2, i_mx=-1, tol=1e-10, rank_tol=1e-9, min_normal_force=1.0,
    )  # fmt: skip
    assert ints.shape == (K.N_INT_PARAMS,) and floats.shape == (K.N_FLOAT_PARAMS,)
    assert (ints[K.IP_N_BASE], ints[K.IP_WRENCH_DIM], ints[K.IP_METHOD], ints[K.IP_MAX_ITER]) == (3, 3, 1, 50)
    assert (ints[K.IP_WARM_START], ints[K.IP_USE_START]) == (1, 0)
    assert (ints[K.IP_FZ], ints[K.IP_MY], ints[K.IP_MX]) == (1, 2, -1)
    assert (floats[K.FP_TOL], floats[K.FP_RANK_TOL], floats[K.FP_MIN_NORMAL_FORCE]) == (1e-10, 1e-9, 1.0)


def test_output_layout_tiles_the_row() -> None:
    lay = K.OutputLayout(n_wrench=6, n_joints=10, n_elements=4)
    blocks = [lay.wrench, lay.joint_torque, lay.spring_load, lay.deflection, lay.complementary_energy]
    fused = [lay.wrench_std, lay.spring_load_std]
    singles = [lay.compatibility_residual, lay.equilibrium_residual, lay.chi2, lay.chi2 + 1]
    cols = np.concatenate([np.arange(lay.n_values)[b] for b in blocks + fused] + [singles])
    assert sorted(cols.tolist()) == list(range(lay.n_values))  # every column once
    assert [b.stop - b.start for b in blocks + fused] == [6, 10, 4, 4, 4, 6, 4]
    assert lay.offsets == (
        *(b.start for b in blocks), lay.compatibility_residual, lay.equilibrium_residual,
        lay.wrench_std.start, lay.spring_load_std.start, lay.chi2,
    )  # fmt: skip
    row = np.arange(lay.n_values, dtype=float)
    views = lay.views(row, np.arange(K.N_INT_OUTPUTS))
    assert views["compatibility_residual"].shape == () and np.shares_memory(views["equilibrium_residual"], row)
    assert int(views["status"]) == K.OUT_STATUS and int(views["unresolved_dim"]) == K.OUT_UNRESOLVED_DIM
    assert int(views["chi2_dof"]) == lay.chi2 + 1


def test_stream_result_views_the_kernel_rows(model: cg.RobotModel) -> None:
    _, Q, QD, QDD = weight_shift(model, duration=0.1, rate=100.0)
    est = cg.EnergyEstimator(model)
    stream = est.stream()
    r = stream.step(Q[0], QD[0], QDD[0])
    lay = est._layout
    row, counts = stream._values[0], stream._counts[0]
    np.testing.assert_array_equal(r.wrench.ravel(), row[lay.wrench])
    np.testing.assert_array_equal(r.deflection, row[lay.deflection])
    assert float(r.compatibility_residual) == row[lay.compatibility_residual]
    assert int(r.status) == counts[K.OUT_STATUS] and int(r.iterations) == counts[K.OUT_ITERATIONS]
    assert np.shares_memory(r.complementary_energy, row) and np.shares_memory(r.null_space_dim, counts)


def test_estimate_by_keyword_with_shared_labels(model: cg.RobotModel) -> None:
    _, Q, QD, QDD = weight_shift(model, duration=0.1, rate=100.0)
    batch = cg.EnergyEstimator(model).estimate_batch(Q, QD, QDD)
    assert isinstance(batch.labels, EstimateLabels)
    assert batch.contact_names == model.contact_names and batch.element_names == model.element_names
    assert batch.method == "energy" and batch.wrench_components == model.wrench_components
    assert batch[1].labels is batch.labels and batch.copy().labels is batch.labels
    with pytest.raises(TypeError):
        Estimate(batch.labels, batch.wrench)  # type: ignore[misc]  # keyword only
    exact = cg.make_estimator("energy_exact", model).estimate_batch(Q[:2], QD[:2], QDD[:2])
    assert exact.method == "energy_exact"


def test_flags_live_in_a_leaf_module() -> None:
    src = Path(cg.__file__).parent
    for name in ("results.py", "_flags.py"):
        tree = ast.parse((src / name).read_text())
        mods = [n.module or "" for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)]
        mods += [a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names]
        assert not any("estimators" in m for m in mods), (name, mods)
    assert {f.name: int(f) for f in cg.Status} == {
        k: v for k, v in vars(_flags).items() if k.isupper() and isinstance(v, int)
    }
    assert K.CONVERGED is _flags.CONVERGED
