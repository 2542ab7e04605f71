"""Off-screen rendering of a run's field exports (pyvista; no display needed).

``studsim render OUTPUT [--preset NAME ...] [--frames N] [--size W,H] [--no-gif] [--all-frames]``
writes ``OUTPUT/render/<preset>_NNNNN.png`` for (up to N evenly spaced) frames of
``OUTPUT/fields/*.pvd`` and an animated ``<preset>.gif``.  Frames before the stud tips reach
the bed are left out unless ``--all-frames``; each frame's title gives the phase and the
stud depth, angle or travel; the camera is fixed over the frames; the colour range is the
99th percentile of the displacement over the frames shown (one sphere that rolled away
does not set it).  Presets:

- ``studs-below``: the studs seen from below, the bed cut away below the stud tips, the
  remaining particles coloured by displacement since the motion started;
- ``section``: a vertical slice through the bed (the plane x = 0, one sphere diameter
  thick) seen from +x, particles coloured by displacement;
- grass runs draw the tufts (green tubes) in both;
- ``fem-stress``: the FEM assembly (coupled runs) warped by its elastic displacement
  (scaled, the factor printed on the image) and coloured by von Mises stress.

The studs are drawn in ``STUD_RGB`` (a test looks for them in the image).
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..errors import UserError
from .fields import read_pvd

PRESETS = ("studs-below", "section", "fem-stress")
STUD_RGB = (220, 30, 30)
FIBRE_RGB_F = (0.1, 0.55, 0.2)
FIBRE_DRAW_RADIUS_M = 0.6e-3


def _frames(folder: Path, kind: str):
    p = folder / "fields" / f"{kind}.pvd"
    return read_pvd(p) if p.exists() else []


def _pick(n_total: int, n_max: int | None):
    if not n_max or n_total <= n_max:
        return list(range(n_total))
    return sorted(set(np.linspace(0, n_total - 1, n_max).round().astype(int).tolist()))


def _spheres(cloud, mask):
    import pyvista as pv
    sub = pv.PolyData(np.asarray(cloud.points)[mask])
    for name in ("radius_m", "displacement_m"):
        sub[name] = np.asarray(cloud[name])[mask]
    sub["displacement_mm"] = np.linalg.norm(sub["displacement_m"], axis=1) * 1e3
    sub["diameter_m"] = 2.0 * sub["radius_m"]
    return sub.glyph(scale="diameter_m", geom=pv.Sphere(radius=0.5, theta_resolution=12, phi_resolution=12),
                     orient=False)


def _quiet_vtk():
    """No VTK warnings on the terminal (an off-screen context warns about the missing display)."""
    from vtkmodules.vtkCommonCore import vtkObject
    vtkObject.GlobalWarningDisplayOff()


def _scale_bar(pl, start, direction, length_m: float = 0.01):
    """A black bar of ``length_m`` in the scene from ``start`` along ``direction``, labelled
    with its length: the picture's scale (a perspective view's holds at the bar's depth)."""
    import pyvista as pv
    a = np.asarray(start, float)
    b = a + length_m * np.asarray(direction, float) / np.linalg.norm(direction)
    pl.add_mesh(pv.Line(a, b), color="black", line_width=4)
    pl.add_point_labels([0.5 * (a + b)], [f"{length_m * 1e3:g} mm"], font_size=12, text_color="black",
                        shape=None, show_points=False, always_visible=True)


def _axes_arrows(pl, origin, length_m: float, axes=("x", "y")):
    """Short labelled arrows along the world axes at ``origin``: the picture's orientation."""
    import pyvista as pv
    colours = {"x": "red", "y": "green", "z": "blue"}
    for ax in axes:
        d = np.eye(3)["xyz".index(ax)]
        pl.add_mesh(pv.Arrow(start=origin, direction=d, scale=length_m, tip_length=0.3, tip_radius=0.08, shaft_radius=0.03),
                    color=colours[ax])
        pl.add_point_labels([np.asarray(origin) + 1.15 * length_m * d], [ax], font_size=12,
                            text_color=colours[ax], shape=None, show_points=False, always_visible=True)


def render_frame(preset: str, particles=None, walls=None, static=None, fem=None, size=(800, 600),
                 title: str = "", clim_mm=None, fibres=None, focus_z: float | None = None, clim_mpa=None):
    """One image (H, W, 3) uint8 of a preset; ``focus_z`` [m] fixes the camera's height
    (default: the stud tips of this frame); ``clim_mpa``: the fem-stress colour range (default:
    0 to this frame's largest stress)."""
    import pyvista as pv
    _quiet_vtk()
    W, H = int(size[0]), int(size[1])
    top, bottom = _bands(H)
    pl = pv.Plotter(off_screen=True, window_size=[W, H - top - bottom])
    pl.set_background("white")
    stud_color = [c / 255 for c in STUD_RGB]
    cbar = None
    if preset == "fem-stress":
        if fem is None:
            raise UserError("fem-stress: the run has no FEM fields (fields/fem.pvd): not a coupled run")
        u = np.asarray(fem["displacement_m"])
        umax = float(np.abs(u).max()) or 1.0
        scale = 2e-3 / umax
        g = fem.copy()
        g.points = np.asarray(fem.points) + scale * u
        g.cell_data["von_mises_MPa"] = np.asarray(fem.cell_data["von_mises_Pa"]) * 1e-6
        vm = np.asarray(g.cell_data["von_mises_MPa"])
        # the whole range, to the largest element stress (the summary's peak is the largest over
        # the run: render_output passes it, so every frame shares it)
        lim = clim_mpa or (0.0, float(vm.max()) or 1.0)
        pl.add_mesh(g, scalars="von_mises_MPa", cmap="viridis", clim=lim, show_edges=False, show_scalar_bar=False)
        title = f"{title}  displacement x{scale:.3g}"
        cbar = ("viridis", lim, "von Mises stress [MPa]")
        c = np.asarray(g.center)
        pl.camera_position = [tuple(c + np.array([0.12, -0.16, -0.10])), tuple(c), (0, 0, 1)]
        b = np.asarray(g.bounds).reshape(3, 2)
        _scale_bar(pl, (b[0, 0], b[1, 0], b[2, 0]), (1, 0, 0))
    else:
        tip_z = float(np.asarray(walls.points)[:, 2].min()) if walls is not None else 0.0
        if particles is not None:
            P = np.asarray(particles.points)
            r = np.asarray(particles["radius_m"])
            if preset == "studs-below":
                mask = P[:, 2] > tip_z
            else:
                mask = np.abs(P[:, 0]) < r
            if mask.any():
                glyphs = _spheres(particles, mask)
                lim = clim_mm or (0.0, float(np.asarray(glyphs["displacement_mm"]).max()) or 1.0)
                pl.add_mesh(glyphs, scalars="displacement_mm", cmap="plasma", clim=lim, show_scalar_bar=False)
                cbar = ("plasma", lim, "displacement since the motion started [mm]")
        if fibres is not None:
            fb = fibres
            if preset == "section":  # the tufts within a slice around x = 0
                fb = fibres.clip_box([-0.006, 0.006, -1, 1, -1, 1], invert=False)
            if fb.n_points:
                pl.add_mesh(fb.tube(radius=FIBRE_DRAW_RADIUS_M) if fb.n_cells else fb, color=FIBRE_RGB_F)
        if walls is not None:
            pl.add_mesh(walls, color=stud_color, show_edges=False, lighting=True)
        if static is not None and preset == "section":
            pl.add_mesh(static, color="lightgrey", opacity=0.15)
        zf = tip_z if focus_z is None else focus_z
        # the studs' reach sets the framing: the bracket and a margin of infill around it
        reach = 0.04
        if walls is not None:
            wb = np.asarray(walls.bounds).reshape(3, 2)
            reach = max(0.02, float(np.max(np.abs(wb[:2]))))
        if preset == "studs-below":
            pl.camera_position = [(0.0, -0.02, zf - 4.0 * reach), (0.0, 0.0, zf + 0.01), (0, 1, 0)]
            # seen from below, x runs to the left: the arrows say so
            _scale_bar(pl, (0.85 * reach, -0.85 * reach, zf - 0.001), (-1, 0, 0))
            _axes_arrows(pl, (-0.7 * reach, -0.85 * reach, zf - 0.001), 0.25 * reach)
        else:
            zc = zf + 0.01
            pl.camera_position = [(4.0 * reach, 0.0, zc), (0.0, 0.0, zc), (0, 0, 1)]
            # just in front of the slice's spheres (x = 10 mm), where the perspective scale is the slice's
            # within a tenth
            _scale_bar(pl, (0.01, -1.2 * reach, zf - 0.002), (0, 1, 0))
            _axes_arrows(pl, (0.01, 1.05 * reach, zf - 0.002), 0.25 * reach, axes=("y", "z"))
    img = pl.screenshot(return_img=True)
    pl.close()
    return _compose(img, W, H, title, cbar)


def _bands(H: int) -> tuple[int, int]:
    """Heights [px] of the title band above the scene and the colour-bar band below it."""
    return max(16, H // 24), max(36, H // 9)


def _compose(scene: np.ndarray, W: int, H: int, title: str, cbar) -> np.ndarray:
    """The frame: a white title band, the scene, and below it a horizontal colour bar with
    ticks and its label (``cbar`` = (colormap, (lo, hi), label) or None), clear of the scene."""
    from matplotlib import colormaps
    from PIL import Image, ImageDraw, ImageFont
    top, bottom = _bands(H)
    im = Image.new("RGB", (W, H), "white")
    im.paste(Image.fromarray(np.asarray(scene)[:, :, :3]), (0, top))
    d = ImageDraw.Draw(im)
    fs = max(9, top - 5)
    font = ImageFont.load_default(size=fs)
    while fs > 7 and d.textlength(title, font=font) > W - 12:  # the whole caption, never cut
        fs -= 1
        font = ImageFont.load_default(size=fs)
    d.text((6, 2), title, fill="black", font=font)
    if cbar is not None:
        cmap, (lo, hi), label = cbar
        x0, x1 = int(0.2 * W), int(0.8 * W)
        y0 = H - bottom + 4
        bh = max(6, bottom // 5)
        ramp = (colormaps[cmap](np.linspace(0, 1, x1 - x0))[:, :3] * 255).astype(np.uint8)
        im.paste(Image.fromarray(np.repeat(ramp[None], bh, axis=0)), (x0, y0))
        small = ImageFont.load_default(size=max(8, fs - 2))
        for k in range(5):
            x = x0 + k * (x1 - x0 - 1) // 4
            v = lo + k * (hi - lo) / 4
            d.line([(x, y0 + bh), (x, y0 + bh + 3)], fill="black")
            txt = f"{v:.3g}"
            d.text((x - d.textlength(txt, font=small) / 2, y0 + bh + 4), txt, fill="black", font=small)
        d.text(((W - d.textlength(label, font=small)) / 2, y0 + bh + 6 + fs), label, fill="black", font=small)
    return np.asarray(im)


def frame_label(t: float, summary: dict | None, cfg: dict | None) -> str:
    """What a frame at motion time ``t`` [s] shows: the phase and the stud depth, angle or travel."""
    if not summary or not cfg:
        return f"t = {t:.2f} s"
    ph = {p["name"]: p for p in summary.get("phases", [])}
    t_low = ph["lower"]["steps"] * ph["lower"]["dt_s"] if "lower" in ph else 0.0
    if t <= t_low + 1e-9 and "lower" in ph:
        depth = cfg.get("protocol.lower_depth_m", 0.0) * t / t_low if t_low else 0.0
        return f"t = {t:.2f} s  lowering, depth {depth * 1e3:.1f} mm"
    if "rotate" in ph:
        return f"t = {t:.2f} s  rotation, {(t - t_low) * cfg.get('protocol.rotation_rate_deg_s', 0.0):.1f} deg"
    return f"t = {t:.2f} s  push, {(t - t_low) * cfg.get('protocol.push_speed_m_s', 0.0) * 1e3:.1f} mm"


def contact_time_s(summary: dict | None, cfg: dict | None) -> float:
    """When the lowering brings the stud tips to the settled bed top [s] (0: at once)."""
    if not summary or not cfg:
        return 0.0
    ph = {p["name"]: p for p in summary.get("phases", [])}
    if "lower" not in ph:
        return 0.0
    t_low = ph["lower"]["steps"] * ph["lower"]["dt_s"]
    depth = cfg.get("protocol.lower_depth_m", 0.0)
    gap = summary.get("tip_start_m", 0.0) - summary.get("bed_top_m", 0.0)
    return max(0.0, min(t_low, t_low * gap / depth)) if depth > 0 else 0.0


def render_output(folder: Path, presets=None, frames: int | None = 24, size=(800, 600), gif: bool = True,
                  progress=None, all_frames: bool = False) -> list[Path]:
    """Render the presets of a run's output folder; returns the files written.  ``progress(preset,
    done, total)`` is called after each frame."""
    import pyvista as pv
    from PIL import Image

    from ..tables import read_run
    folder = Path(folder)
    if not (folder / "fields" / "walls.pvd").exists():
        raise UserError(f"{folder}: no fields/walls.pvd (run with record.field_interval_s > 0)")
    asked = presets is not None
    presets = list(presets or PRESETS)
    for p in presets:
        if p not in PRESETS:
            raise UserError(f"--preset {p!r}: choose from {', '.join(PRESETS)}")
    try:
        summary, cfg = read_run(folder)
    except UserError:  # fields without a finished run: frames by time only
        summary, cfg = None, None
    parts = dict(_frames(folder, "particles"))
    fibres = dict(_frames(folder, "fibres"))
    wall_frames = _frames(folder, "walls")
    fems = _frames(folder, "fem")
    if "fem-stress" in presets and not fems:
        if asked:
            raise UserError(f"--preset fem-stress: {folder} has no FEM fields (fields/fem.pvd): not a coupled run")
        presets.remove("fem-stress")
    static_p = folder / "fields" / "walls_static.vtu"
    static = pv.read(static_p) if static_p.exists() else None
    out_dir = folder / "render"
    out_dir.mkdir(exist_ok=True)
    written = []
    # frames from the studs' contact with the bed on (all of them when asked, or when none is later)
    t0 = 0.0 if all_frames else contact_time_s(summary, cfg)
    shown = [k for k, (t, _) in enumerate(wall_frames) if t >= t0 - 1e-9] or list(range(len(wall_frames)))
    idx = [shown[k] for k in _pick(len(shown), frames)]
    # one colour range over the frames shown, so the animation does not flicker: the 99th
    # percentile of the last frame's displacements (a sphere that rolled away does not set it)
    t_last = wall_frames[idx[-1]][0]
    dmax = 1.0
    if t_last in parts:
        last = pv.read(parts[t_last])
        d = np.linalg.norm(np.asarray(last["displacement_m"]), axis=1) * 1e3
        dmax = float(np.percentile(d, 99.0)) if len(d) else 1.0
        dmax = dmax or 1.0
    # one camera height over the frames: the stud tips at the last frame shown
    focus_z = float(np.asarray(pv.read(wall_frames[idx[-1]][1]).points)[:, 2].min())
    # one stress range over the FEM frames: 0 to the largest element stress of any of them
    vmax = 0.0
    if "fem-stress" in presets:
        for _, f in fems:
            vmax = max(vmax, float(np.asarray(pv.read(f).cell_data["von_mises_Pa"]).max()) * 1e-6)
    for preset in presets:
        images = []
        seq = idx if preset != "fem-stress" else _pick(len(fems), frames)
        for n, k in enumerate(seq):
            if preset == "fem-stress":
                t, f = fems[k]
                img = render_frame(preset, fem=pv.read(f), size=size, title=frame_label(t, summary, cfg),
                                   clim_mpa=(0.0, vmax or 1.0))
            else:
                t, wf = wall_frames[k]
                pf, ff = parts.get(t), fibres.get(t)
                img = render_frame(preset, particles=pv.read(pf) if pf else None, walls=pv.read(wf),
                                   static=static, size=size, title=frame_label(t, summary, cfg),
                                   clim_mm=(0.0, dmax), fibres=pv.read(ff) if ff else None, focus_z=focus_z)
            p = out_dir / f"{preset}_{n:05d}.png"
            Image.fromarray(img).save(p)
            written.append(p)
            images.append(Image.fromarray(img))
            if progress:
                progress(preset, n + 1, len(seq))
        if gif and len(images) > 1:
            g = out_dir / f"{preset}.gif"
            images[0].save(g, save_all=True, append_images=images[1:], duration=150, loop=0)
            written.append(g)
    return written
