"""A palette assignment as files a lab can build from, and read back.

``export_object`` writes into a new folder:
- ``parts/<material>.stl``: each solid material's region, closed and manifold (the boundary of
  its tets; regions that touch themselves along an edge or at a vertex are first made manifold by
  ``make_manifold``, which reassigns the tets around each such edge or vertex to the material most
  of them have, and the infill is then re-fitted to the ten moments);
- ``parts/<material>_infill<NN>.stl``: for an infilled material, the region printed at one infill
  (bands ``infill_step`` wide; the band is printed at its tets' volume-weighted mean infill, so
  each band keeps its mass): a slicer's modifier mesh;
- ``object.3mf``: every part together, one object per part;
- ``object.vtu``: the exact assignment, the tet mesh with per-tet material, infill, E, nu, rho;
- ``object_field.npz``: the simulator's field of the object as printed (banded infill), for
  ``rbadv evaluate --material``;
- ``manifest.json``: per part and in total, volume, mass and the ten moments recomputed from the
  exported surfaces (divergence theorem, trimesh), against the reference's;
- ``cutaway.png``: a section through the centre of mass, coloured by material and infill.
``read_back`` turns the exported parts into a per-tet field on a tet mesh (each tet takes the
part whose surface winds around its centroid): the round trip.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rbadv.fabrication.assignment import PaletteAssignment, fit_infill
from rbadv.fabrication.palette import AIR_DENSITY, Palette
from rbadv.fabrication.regions import NUDGE, make_manifold, region_surface

MANIFEST_VERSION = 1


# --- moments of a closed surface --------------------------------------------------------------
def surface_moments(vertices: np.ndarray, faces: np.ndarray, density: float) -> np.ndarray:
    """The ten moments (rbadv.moments order: m0, m1 xyz, m2 xx yy zz xy xz yz, about the origin) of
    the solid a closed, outward surface bounds, at ``density`` [kg/m^3] (trimesh's mass properties)."""
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=False)
    mp = m.mass_properties  # volume, center_mass, inertia about the centre of mass (density 1)
    vol = float(mp["volume"])
    c = np.asarray(mp["center_mass"])
    Ic = np.asarray(mp["inertia"])
    S = 0.5 * np.trace(Ic) * np.eye(3) - Ic + vol * np.outer(c, c)  # int x x^T dV about the origin
    out = np.empty(10)
    out[0] = vol
    out[1:4] = vol * c
    out[4:] = [S[0, 0], S[1, 1], S[2, 2], S[0, 1], S[0, 2], S[1, 2]]
    return density * out


def _check_surface(vertices, faces) -> dict:
    """What an independent reader (trimesh, vertices merged as an STL reader does) says."""
    import trimesh

    m = trimesh.Trimesh(vertices, faces, process=True)
    return dict(watertight=bool(m.is_watertight), winding_consistent=bool(m.is_winding_consistent),
                is_volume=bool(m.is_volume), faces=int(len(m.faces)), bodies=int(len(m.split(only_watertight=False))))


# --- bands -----------------------------------------------------------------------------------
def banded_infill(assignment: PaletteAssignment, vertices, tets, volumes: np.ndarray, step: float):
    """(band id (T,) (-1: solid or void), printed infill (T,)): each infilled tet's band of width
    ``step`` (bands made manifold like the materials, tets moving only between bands of their own
    material), printed at the band's volume-weighted mean infill (the band keeps its mass)."""
    pal = assignment.palette
    S = len(pal.materials)
    band = -np.ones(assignment.num_tets, dtype=np.int64)
    printed = assignment.infill.copy()
    nb = int(np.ceil((1.0 - pal.infill_min) / step - 1e-9))
    for k in range(S):
        if not pal.materials[k].infill:
            continue
        sel = assignment.index == k
        band[sel] = np.minimum(np.floor((assignment.infill[sel] - pal.infill_min) / step + 1e-9).astype(np.int64),
                               nb - 1)
        labels = np.where(sel, band, -2)
        labels, _ = make_manifold(labels, vertices, tets, sorted(set(band[sel].tolist())), volumes, movable=sel)
        band[sel] = labels[sel]
        ids = np.flatnonzero(sel)
        for j in np.unique(band[sel]):
            t = ids[band[sel] == j]
            printed[t] = float((assignment.infill[t] * volumes[t]).sum() / volumes[t].sum())
    return band, printed


def fit_bands(parts: list[dict], fixed_moments: np.ndarray, m_ref, infill_min: float, length: float, *,
              tol: float = 1e-12) -> bool:
    """Re-fit each band's printed infill so the object as printed (one infill per band) has the ten
    moments ``m_ref`` on the tet mesh: the bands' masses projected (``project_moments``, one column per
    band: its tets' moments per unit mass) inside [infill_min, 1] from their means;
    ``fixed_moments``: the solids' and the voids' (air). Sets each band's "infill" in place; False
    (means kept) where no infill reaches. The exported surfaces differ from the tets only by the
    split vertices' ``NUDGE`` (the manifest gives both figures)."""
    from rbadv.moments.projection import project_moments

    bands = [b for p in parts for b in p.get("infill_bands", [])]
    if not bands:
        return False
    unit = np.array([b["_tet_moments"] for b in bands]).T  # (10, B) per unit density of the band
    vol = unit[0].copy()
    rho = np.array([b["_rho_solid"] for b in bands])
    phi0 = np.array([b["infill"] for b in bands])
    try:
        proj = project_moments(rho * phi0 * vol, unit / vol, np.asarray(m_ref) - fixed_moments,
                               rho * infill_min * vol, rho * vol, length=length, tol=tol)
    except ValueError:
        return False
    for b, w, r, v in zip(bands, proj.w, rho, vol):
        b["infill"] = float(min(max(w / (r * v), infill_min), 1.0))
    return True


# --- export ------------------------------------------------------------------------------------
def export_object(assignment: PaletteAssignment, vertices, tets, m_ref, out_dir, *, infill_step: float = 0.05,
                  force: bool = False, manifold: bool = True, log=print) -> dict:
    """Write the files of the module doc into ``out_dir`` (a new folder, or ``force``); returns the
    manifest. ``manifold``: repair regions first (the assignment's infill re-fitted to ``m_ref``)."""
    from rbadv.mesh.tetmesh import signed_volumes
    from rbadv.moments.matrix import MOMENT_NAMES, body_size, moment_matrix, moment_scales, relative_moment_errors
    from rbadv.recording.atomic import savefig, write_json

    out = Path(out_dir)
    if out.exists() and any(out.iterdir()) and not force:
        raise ValueError(f"--out: {out} exists and is not empty (allowed: a new folder, or --force to write into it)")
    if not (0.0 < infill_step <= 1.0):
        raise ValueError(f"--infill-step: got {infill_step!r} (allowed: (0, 1])")
    (out / "parts").mkdir(parents=True, exist_ok=True)
    vertices = np.asarray(vertices, dtype=np.float64)
    tets = np.asarray(tets)
    V = signed_volumes(vertices, tets)
    A = moment_matrix(vertices, tets)
    m_ref = np.asarray(m_ref, dtype=np.float64)
    L = body_size(vertices)
    pal = assignment.palette
    S = len(pal.materials)
    repaired_tets = 0
    if manifold:
        index, repaired_tets = make_manifold(assignment.index, vertices, tets, list(range(S)), V)
        if repaired_tets:
            infill, errs = fit_infill(pal, index, np.where(index == assignment.index, assignment.infill, 1.0),
                                      vertices, tets, m_ref)
            assignment = PaletteAssignment(pal, index, infill, errs, assignment.smoothing,
                                           assignment.manifold_changes + repaired_tets)
            log(f"export: {repaired_tets} tets reassigned to make every material's region manifold;"
                f" infill re-fitted (moments max rel. error {errs.max():.2g})")
    assignment.save(out / "assignment.npz")
    band, printed = banded_infill(assignment, vertices, tets, V, infill_step)
    scales = moment_scales(m_ref[0], L)

    parts, surfaces = [], {}
    fixed_tets = np.zeros(10)  # the solids' and the voids' moments on the tet mesh
    for k in range(S):
        mask = assignment.index == k
        if not mask.any():
            continue
        mat = pal.materials[k]
        pv, pf = region_surface(vertices, tets, mask)
        unit = surface_moments(pv, pf, 1.0)
        entry = dict(name=mat.name, file=f"parts/{mat.name}.stl", tets=int(mask.sum()),
                     surface=_check_surface(pv, pf), volume_m3=float(unit[0]), source=mat.source)
        surfaces[entry["file"]] = (pv, pf)
        if mat.infill:
            bands = []
            for j in np.unique(band[mask]):
                sel = mask & (band == j)
                bv, bf = region_surface(vertices, tets, sel)
                fname = f"parts/{mat.name}_infill{int(round(100 * (pal.infill_min + j * infill_step))):03d}.stl"
                surfaces[fname] = (bv, bf)
                bands.append(dict(file=fname, infill=float(printed[sel][0]),
                                  band=[pal.infill_min + j * infill_step, min(pal.infill_min + (j + 1) * infill_step, 1.0)],
                                  tets=int(sel.sum()), surface=_check_surface(bv, bf),
                                  _unit_moments=surface_moments(bv, bf, 1.0), _tet_moments=A[:, sel] @ V[sel],
                                  _rho_solid=mat.rho, _tets=sel))
            entry["infill_bands"] = bands
        else:
            entry.update(_unit_moments=unit, _rho=mat.rho)
            fixed_tets += mat.rho * (A[:, mask] @ V[mask])
        parts.append(entry)
    # the cavities hold air: the outer surface's solid minus the parts, at the density of air
    ov, of = region_surface(vertices, tets, np.ones(len(tets), dtype=bool))
    surfaces["parts/outer.stl"] = (ov, of)
    outer = surface_moments(ov, of, 1.0)
    taken = sum((b["_unit_moments"] for p in parts for b in p.get("infill_bands", [])), np.zeros(10))
    taken = taken + sum((p["_unit_moments"] for p in parts if "_unit_moments" in p), np.zeros(10))
    air = AIR_DENSITY * (outer - taken)
    void = assignment.index == len(pal.materials)
    fixed_tets += AIR_DENSITY * (A[:, void] @ V[void])
    bands_exact = fit_bands(parts, fixed_tets, m_ref, pal.infill_min, L)
    total = sum((p["_rho"] * p["_unit_moments"] for p in parts if "_rho" in p), np.zeros(10))
    for p in parts:  # masses and moments at the printed infill
        if "infill_bands" in p:
            for b in p["infill_bands"]:
                b["density_kg_m3"] = b["_rho_solid"] * b["infill"]
                m = b["density_kg_m3"] * b.pop("_unit_moments")
                b.pop("_rho_solid")
                b.pop("_tet_moments")
                b.update(mass_kg=float(m[0]), moments=m.tolist())
                total += m
                printed[b.pop("_tets")] = b["infill"]
            p["mass_kg"] = float(sum(b["mass_kg"] for b in p["infill_bands"]))
            p["moments"] = np.sum([b["moments"] for b in p["infill_bands"]], axis=0).tolist()
        else:
            m = p.pop("_rho") * p.pop("_unit_moments")
            p.update(mass_kg=float(m[0]), moments=m.tolist(), density_kg_m3=float(m[0] / p["volume_m3"]))
    with_air = total + air
    exact = A @ (assignment.densities() * V)
    on_tets = A @ (pal.density(assignment.index, printed) * V)
    err_exp = relative_moment_errors(with_air, m_ref, scales)
    manifest = dict(
        format_version=MANIFEST_VERSION, palette=pal.name, materials=[m.__dict__ for m in pal.materials],
        infill_model=dict(E=f"{pal.infill_coefficient:g} phi^{pal.infill_exponent:g} E_s", rho="phi rho_s",
                          source=pal.source, min=pal.infill_min, step=infill_step),
        tets=int(len(tets)), counts=assignment.counts(), tets_reassigned_for_manifold=repaired_tets,
        band_infill_fitted_to_moments=bands_exact, nudge=NUDGE,
        parts=parts, outer=dict(file="parts/outer.stl", surface=_check_surface(ov, of), volume_m3=float(outer[0])),
        moment_names=list(MOMENT_NAMES), reference_moments=m_ref.tolist(),
        moments_exported=with_air.tolist(), moments_exported_without_air=total.tolist(), air_moments=air.tolist(),
        relative_errors_exported=err_exp.tolist(),
        relative_errors_exported_without_air=relative_moment_errors(total, m_ref, scales).tolist(),
        relative_errors_assigned=relative_moment_errors(exact, m_ref, scales).tolist(),
        max_relative_error_exported=float(err_exp.max()),
        max_relative_error_assigned=float(relative_moment_errors(exact, m_ref, scales).max()),
        max_relative_error_printed_on_tets=float(relative_moment_errors(on_tets, m_ref, scales).max()),
        files=dict(threemf="object.3mf", vtu="object.vtu", field="object_field.npz", cutaway="cutaway.png",
                   assignment="assignment.npz"),
    )
    for f, (pv, pf) in surfaces.items():
        _write_stl(out / f, pv, pf)
    _write_3mf(out / "object.3mf", [(p["name"], out / p["file"]) for p in parts])
    _write_vtu(out / "object.vtu", vertices, tets, assignment, printed)
    save_object_field(out / "object_field.npz", assignment, printed)
    fig = cutaway_figure(vertices, tets, assignment, printed)
    savefig(fig, out / "cutaway.png", dpi=130)
    import matplotlib.pyplot as plt

    plt.close(fig)
    # what an STL reader gets back (float32 coordinates, vertices merged): the moments again
    back = AIR_DENSITY * moments_of_file(out / "parts" / "outer.stl")
    for p in parts:
        for b in p.get("infill_bands") or [dict(file=p["file"], density_kg_m3=p["density_kg_m3"])]:
            m = moments_of_file(out / b["file"])
            back += (b["density_kg_m3"] - AIR_DENSITY) * m
    manifest["moments_stl_read_back"] = back.tolist()
    manifest["max_relative_error_stl_read_back"] = float(relative_moment_errors(back, m_ref, scales).max())
    write_json(out / "manifest.json", manifest, indent=1)
    return manifest


def moments_of_file(path) -> np.ndarray:
    """The ten moments per unit density of the solid a closed STL bounds (read by trimesh)."""
    import trimesh

    m = trimesh.load(path, file_type="stl", force="mesh")
    return surface_moments(np.asarray(m.vertices), np.asarray(m.faces), 1.0)


def _write_stl(path: Path, vertices, faces) -> None:
    import trimesh

    from rbadv.recording.atomic import write_bytes

    write_bytes(path, trimesh.Trimesh(vertices, faces, process=False).export(file_type="stl"))


def _write_3mf(path: Path, parts) -> None:
    import trimesh

    from rbadv.recording.atomic import write_bytes

    scene = trimesh.Scene()
    for name, f in parts:
        scene.add_geometry(trimesh.load(f, file_type="stl", force="mesh"), geom_name=name, node_name=name)
    write_bytes(path, trimesh.exchange.threemf.export_3MF(scene))


def _write_vtu(path: Path, vertices, tets, assignment: PaletteAssignment, printed) -> None:
    import meshio

    from rbadv.recording.atomic import commit, prepare

    e = assignment.palette.effective(assignment.index, printed)
    mesh = meshio.Mesh(vertices, [("tetra", np.asarray(tets))],
                       cell_data={"material": [assignment.index.astype(np.int32)], "infill_exact": [assignment.infill],
                                  "infill_printed": [printed], "E": [e["E"]], "nu": [e["nu"]],
                                  "density": [e["rho"] * e["alpha"]]})
    final, part = prepare(path)  # meshio writes to a name: a partial file beside it, then renamed
    meshio.write(str(part), mesh, file_format="vtu")
    commit(part, final)


def palette_bounds(palette: Palette):
    """The MaterialBounds spanning every field a palette can make (its hull: the file's own check)."""
    from rbadv.fabrication.palette import VOID_ALPHA, VOID_E, VOID_NU
    from rbadv.field.material_field import MaterialBounds

    S = len(palette.materials)
    idx = np.repeat(np.arange(S + 1), 2)
    phi = np.tile([palette.infill_min, 1.0], S + 1)
    e = palette.effective(idx, phi)
    E = np.append(e["E"], VOID_E)
    nu = np.append(e["nu"], VOID_NU)
    rho = e["rho"]
    return MaterialBounds(E_min=float(E.min()) * (1 - 1e-12), E_max=float(E.max()) * (1 + 1e-12),
                          nu_min=float(nu.min()) - 1e-9, nu_max=float(nu.max()) + 1e-9,
                          rho_min=float(rho.min()) * (1 - 1e-12), rho_max=float(rho.max()) * (1 + 1e-12),
                          alpha_min=VOID_ALPHA * (1 - 1e-9), optimise_alpha=True, viscosity_min=0.0,
                          viscosity_max=float(e["viscosity"].max()) * (1 + 1e-12) + 1e-9)


def save_object_field(path, assignment: PaletteAssignment, infill) -> None:
    """The simulator's field of the assignment at ``infill`` (T,), checked against and stored with its
    palette's hull (``palette_bounds``), and the palette's name (``rbadv evaluate`` then checks the
    file against that hull instead of the scene's search box)."""
    from rbadv.field.material_field import FORMAT_VERSION, MaterialField
    from rbadv.recording.atomic import savez

    e = assignment.palette.effective(assignment.index, infill)
    fld = MaterialField(e["E"], e["nu"], e["rho"], e["alpha"], e["viscosity"])
    b = palette_bounds(assignment.palette)
    fld.validate(b)
    savez(path, E=fld.E, nu=fld.nu, rho=fld.rho, alpha=fld.alpha, viscosity=fld.viscosity,
          format_version=np.array(FORMAT_VERSION), bounds=b.as_array(), palette=np.array(assignment.palette.name))


def palette_of_file(path) -> str | None:
    """The palette an ``object_field.npz`` was made from (None: an ordinary material field)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            return str(z["palette"]) if "palette" in z.files else None
    except (OSError, ValueError):
        return None


# --- the cut-away -----------------------------------------------------------------------------
def cutaway_figure(vertices, tets, assignment: PaletteAssignment, infill, axis: int | None = None):
    """Section through the centre of mass normal to ``axis`` (default: the body's longest extent's
    normal plane), each cut tet filled with its material's colour, lighter for sparser infill."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection
    from matplotlib.patches import Patch

    x = np.asarray(vertices)[np.asarray(tets)]  # (T, 4, 3)
    ext = np.ptp(np.asarray(vertices), axis=0)
    if axis is None:
        axis = int(np.argmin(ext))
    dens = assignment.densities()
    w = dens * np.abs(np.einsum("ti,ti->t", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]), x[:, 3] - x[:, 0]))
    c = (w[:, None] * x.mean(axis=1)).sum(0) / w.sum()
    s = x[:, :, axis] - c[axis]
    others = [i for i in range(3) if i != axis]
    polys, cols = [], []
    names = assignment.palette.names
    cmap = plt.get_cmap("tab10")
    for t in np.flatnonzero((s.min(axis=1) < 0) & (s.max(axis=1) > 0)):
        pts = []
        for i in range(4):
            for j in range(i + 1, 4):
                if (s[t, i] < 0) != (s[t, j] < 0):
                    a = s[t, i] / (s[t, i] - s[t, j])
                    pts.append((x[t, i] + a * (x[t, j] - x[t, i]))[others])
        pts = np.array(pts)
        ctr = pts.mean(0)
        pts = pts[np.argsort(np.arctan2(pts[:, 1] - ctr[1], pts[:, 0] - ctr[0]))]
        polys.append(pts)
        k = assignment.index[t]
        if names[k] == "void":
            cols.append((1, 1, 1, 1))
        else:
            base = np.array(cmap(k % 10))
            cols.append(tuple(base[:3] * infill[t] + (1 - infill[t]) * 1.0) + (1.0,))
    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    ax.add_collection(PolyCollection(polys, facecolors=cols, edgecolors=(0, 0, 0, 0.15), linewidths=0.2))
    allp = np.concatenate(polys) if polys else np.zeros((1, 2))
    ax.set_xlim(allp[:, 0].min(), allp[:, 0].max())
    ax.set_ylim(allp[:, 1].min(), allp[:, 1].max())
    ax.set_aspect("equal")
    lab = "xyz"
    ax.set_xlabel(f"{lab[others[0]]} [m]")
    ax.set_ylabel(f"{lab[others[1]]} [m]")
    ax.set_title(f"section {lab[axis]} = {c[axis]:.3g} m (centre of mass); lighter: sparser infill", fontsize=9)
    handles = [Patch(color=cmap(k % 10), label=n) for k, n in enumerate(names) if n != "void"]
    handles.append(Patch(facecolor="white", edgecolor="k", label="void (air)"))
    ax.legend(handles=handles, fontsize=7, loc="upper right")
    fig.tight_layout()
    return fig


# --- the round trip ----------------------------------------------------------------------------
def winding_numbers(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, chunk: int = 256) -> np.ndarray:
    """Exact generalised winding numbers of a triangle surface at ``points`` (Van Oosterom & Strackee's
    solid angle, summed)."""
    tri = vertices[faces]  # (F, 3, 3)
    out = np.empty(len(points))
    for s0 in range(0, len(points), chunk):
        p = points[s0:s0 + chunk, None, None, :]
        r = tri[None] - p  # (P, F, 3, 3)
        n = np.linalg.norm(r, axis=-1)
        a, b, c = r[:, :, 0], r[:, :, 1], r[:, :, 2]
        det = np.einsum("pfi,pfi->pf", a, np.cross(b, c))
        den = (n[..., 0] * n[..., 1] * n[..., 2] + np.einsum("pfi,pfi->pf", a, b) * n[..., 2]
               + np.einsum("pfi,pfi->pf", b, c) * n[..., 0] + np.einsum("pfi,pfi->pf", c, a) * n[..., 1])
        out[s0:s0 + chunk] = 2.0 * np.arctan2(det, den).sum(axis=1) / (4.0 * np.pi)
    return out


def read_back(folder, vertices, tets):
    """The exported object of ``folder`` (its manifest and part files, read as an STL reader reads them)
    as the simulator's field on the tet mesh (vertices, tets): each tet takes the infill band (or
    solid part) whose surface winds around its centroid, else void. Returns (field, details)."""
    import trimesh

    from rbadv.fabrication.palette import load_palette

    folder = Path(folder)
    man = json.loads((folder / "manifest.json").read_text())
    if man.get("format_version") != MANIFEST_VERSION:
        raise ValueError(f"{folder / 'manifest.json'}: format_version {man.get('format_version')!r}"
                         f" (allowed: {MANIFEST_VERSION})")
    pal = load_palette(man["palette"])
    names = pal.names
    cent = np.asarray(vertices)[np.asarray(tets)].mean(axis=1)
    T = len(cent)
    index = np.full(T, names.index("void") if pal.void else -1, dtype=np.int64)
    infill = np.ones(T)
    hits = np.zeros(T, dtype=np.int64)
    for p in man["parts"]:
        pieces = p.get("infill_bands") or [dict(file=p["file"], infill=1.0)]
        for b in pieces:
            m = trimesh.load(folder / b["file"], file_type="stl", force="mesh")
            inside = winding_numbers(cent, np.asarray(m.vertices), np.asarray(m.faces)) > 0.5
            index[inside] = names.index(p["name"])
            infill[inside] = b["infill"]
            hits += inside
    if (index < 0).any():
        raise ValueError(f"{folder}: {int((index < 0).sum())} tets lie in no part and the palette has no void")
    if (hits > 1).any():
        raise ValueError(f"{folder}: {int((hits > 1).sum())} tets lie in more than one part (overlapping parts)")
    a = PaletteAssignment(pal, index, infill, np.zeros(10))
    e = pal.effective(index, infill)
    from rbadv.field.material_field import MaterialField

    return MaterialField(e["E"], e["nu"], e["rho"], e["alpha"], e["viscosity"]), dict(assignment=a, manifest=man)
