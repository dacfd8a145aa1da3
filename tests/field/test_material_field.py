"""Material fields: bounds, validation, the normalised parameterisation, files, torch path."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from rbadv.field.material_field import (
    FORMAT_VERSION,
    MaterialBounds,
    MaterialField,
    from_normalised_torch,
    load_material,
)


def test_default_bounds_are_the_papers():
    """Defaults: E in [2.5e9, 6.5e11] Pa, nu in [0.2, 0.4], rho in [800, 11300] kg/m^3, alpha >= 1e-3."""
    b = MaterialBounds()
    assert (b.E_min, b.E_max, b.nu_min, b.nu_max, b.rho_min, b.rho_max) == (2.5e9, 6.5e11, 0.2, 0.4, 800.0, 11300.0)
    assert b.alpha_min == 1e-3 and b.optimise_alpha and b.num_fields == 4
    assert MaterialBounds(optimise_alpha=False).field_names == ("E", "nu", "rho")


@pytest.mark.parametrize(
    "kwargs, field",
    [(dict(E_min=0.0), "E"), (dict(E_min=1e12), "E"), (dict(nu_max=0.5), "nu"), (dict(nu_min=-1.0), "nu"),
     (dict(rho_min=-1.0), "rho"), (dict(alpha_min=0.0), "alpha"), (dict(alpha_min=1.0), "alpha"),
     (dict(E_max=float("nan")), "E_max")],
)
def test_bad_bounds_raise_naming_the_field(kwargs, field):
    """Inconsistent or non-finite bounds raise a ValueError that names the field."""
    with pytest.raises(ValueError, match=f"MaterialBounds.{field}"):
        MaterialBounds(**kwargs)


def test_bounds_array_round_trip():
    """as_array/from_array reproduce the bounds exactly (used by the .npz files)."""
    b = MaterialBounds(E_min=5e9, optimise_alpha=False)
    assert MaterialBounds.from_array(b.as_array()) == b


def test_validate_names_field_range_and_tet():
    """A value outside the bounds raises with the field, the allowed range and the first bad tet."""
    b = MaterialBounds()
    f = MaterialField.uniform(5, 1e10, 0.3, 2500.0)
    f.validate(b)
    f.rho[3] = 12000.0
    with pytest.raises(ValueError, match=r"material\.rho: 1 values outside the allowed range \[800, 11300\] kg/m\^3 "
                                         r"\(first: tet 3"):
        f.validate(b)
    g = MaterialField.uniform(5, 1e10, 0.3, 2500.0, alpha=0.5)
    with pytest.raises(ValueError, match="alpha.*exactly 1"):
        g.validate(MaterialBounds(optimise_alpha=False))
    with pytest.raises(ValueError, match=r"expected shape \(6,\)"):
        f.validate(b, num_tets=6)


def test_field_rejects_wrong_shapes_and_nan():
    """Arrays of different lengths or holding NaN are refused at construction."""
    with pytest.raises(ValueError, match=r"MaterialField\.nu: expected shape \(3,\)"):
        MaterialField(np.ones(3), np.ones(4), np.ones(3), np.ones(3))
    with pytest.raises(ValueError, match="MaterialField.rho: contains NaN"):
        MaterialField(np.ones(3), np.ones(3), np.array([1.0, np.nan, 1.0]), np.ones(3))


@pytest.mark.parametrize("optimise_alpha", [True, False])
def test_normalised_round_trip_and_end_points(optimise_alpha):
    """from_normalised(to_normalised(f)) == f to rounding; -1/+1 map exactly onto the bounds; E is log-scaled."""
    b = MaterialBounds(optimise_alpha=optimise_alpha)
    f = MaterialField.random(200, b, seed=3)
    f.validate(b)
    x = f.to_normalised(b)
    assert x.shape == (200, b.num_fields) and np.abs(x).max() <= 1.0
    g = MaterialField.from_normalised(x, b)
    for k in ("E", "nu", "rho", "alpha"):
        np.testing.assert_allclose(getattr(g, k), getattr(f, k), rtol=1e-13)
    ends = MaterialField.from_normalised(np.array([[-1.0] * b.num_fields, [1.0] * b.num_fields,
                                                   [0.0] * b.num_fields]), b)
    assert ends.E[0] == b.E_min and ends.E[1] == b.E_max
    assert ends.rho[0] == b.rho_min and ends.rho[1] == b.rho_max and ends.nu[1] == b.nu_max
    assert ends.E[2] == pytest.approx(math.sqrt(b.E_min * b.E_max), rel=1e-14)  # log scale midpoint
    assert ends.rho[2] == pytest.approx(0.5 * (b.rho_min + b.rho_max), rel=1e-15)
    if optimise_alpha:
        assert ends.alpha[0] == b.alpha_min and ends.alpha[1] == 1.0
    else:
        assert (ends.alpha == 1.0).all()


def test_normalised_input_out_of_range_raises():
    """Normalised values beyond [-1, 1] (or NaN, or the wrong column count) raise; nothing is clamped."""
    b = MaterialBounds()
    x = np.zeros((4, 4))
    x[2, 1] = 1.0 + 1e-12
    with pytest.raises(ValueError, match=r"outside the allowed range \[-1, 1\] \(first: tet 2, field nu"):
        MaterialField.from_normalised(x, b)
    x[2, 1] = np.nan
    with pytest.raises(ValueError, match="field nu"):
        MaterialField.from_normalised(x, b)
    with pytest.raises(ValueError, match=r"expected shape \(T, 3\)"):
        MaterialField.from_normalised(np.zeros((4, 4)), MaterialBounds(optimise_alpha=False))


def test_save_load_round_trip(tmp_path):
    """save/load keep every array bit for bit, the bounds and the format version."""
    b = MaterialBounds(E_min=5e9, optimise_alpha=False)
    f = MaterialField.random(50, b, seed=1)
    p = tmp_path / "field.npz"
    f.save(p, b)
    g, b2 = load_material(p)
    assert b2 == b
    for k in ("E", "nu", "rho", "alpha"):
        assert np.array_equal(getattr(g, k), getattr(f, k))
    with np.load(p) as z:
        assert int(z["format_version"]) == FORMAT_VERSION
    q = tmp_path / "nobounds.npz"
    f.save(q)
    assert load_material(q)[1] is None and np.array_equal(MaterialField.load(q).E, f.E)


def test_load_rejects_other_versions_and_out_of_bounds(tmp_path):
    """A file of another format version, or whose field leaves its stored bounds, raises on load."""
    b = MaterialBounds()
    f = MaterialField.uniform(3, 1e10, 0.3, 2500.0)
    p = tmp_path / "v.npz"
    np.savez(p, E=f.E, nu=f.nu, rho=f.rho, alpha=f.alpha, format_version=np.array(99))
    with pytest.raises(ValueError, match="format_version 99"):
        load_material(p)
    q = tmp_path / "oob.npz"
    np.savez(q, E=f.E * 1e3, nu=f.nu, rho=f.rho, alpha=f.alpha, format_version=np.array(FORMAT_VERSION),
             bounds=b.as_array())
    with pytest.raises(ValueError, match=r"\.E: 3 values outside"):
        load_material(q)


def test_per_tet_mass():
    """Mass per tet is rho * alpha * V [kg]."""
    f = MaterialField(np.full(2, 1e10), np.full(2, 0.3), np.array([1000.0, 2000.0]), np.array([0.5, 1.0]))
    np.testing.assert_array_equal(f.per_tet_mass(np.array([1e-3, 2e-3])), [0.5, 4.0])


@pytest.mark.parametrize("optimise_alpha", [True, False])
def test_torch_map_matches_numpy_and_has_exact_gradients(optimise_alpha):
    """from_normalised_torch equals from_normalised and its gradients are the map's derivatives,
    also at the bounds (x = ±1)."""
    b = MaterialBounds(optimise_alpha=optimise_alpha)
    x_np = np.random.default_rng(0).uniform(-1, 1, size=(6, b.num_fields))
    x_np[0] = 1.0
    x_np[1] = -1.0
    x = torch.tensor(x_np, dtype=torch.float64, requires_grad=True)
    out = from_normalised_torch(x, b)
    ref = MaterialField.from_normalised(x_np, b)
    for k in ("E", "nu", "rho", "alpha"):
        np.testing.assert_allclose(out[k].detach().numpy(), getattr(ref, k), rtol=1e-14)
    (out["E"].sum() + out["rho"].sum() + out["alpha"].sum()).backward()
    g = x.grad.numpy()
    dlog = math.log(b.E_max) - math.log(b.E_min)
    np.testing.assert_allclose(g[:, 0], ref.E * dlog / 2, rtol=1e-13)
    np.testing.assert_allclose(g[:, 2], np.full(6, (b.rho_max - b.rho_min) / 2), rtol=1e-14)
    assert (g[:, 1] == 0).all()
    if optimise_alpha:
        np.testing.assert_allclose(g[:, 3], np.full(6, (1 - b.alpha_min) / 2), rtol=1e-14)


def test_torch_map_refuses_bad_input():
    """The torch map wants float64 and values in [-1, 1]."""
    b = MaterialBounds()
    with pytest.raises(ValueError, match="float64"):
        from_normalised_torch(torch.zeros((2, 4), dtype=torch.float32), b)
    with pytest.raises(ValueError, match=r"\[-1, 1\]"):
        from_normalised_torch(torch.full((2, 4), 1.5, dtype=torch.float64), b)
