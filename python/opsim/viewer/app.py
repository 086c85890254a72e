"""The viser side of the viewer: scene nodes, GUI panel and mouse interaction.

:class:`ViserRenderer` is the :class:`~opsim.viewer.sim.Simulation`'s renderer. Its ``on_*``
methods run on the simulation thread and are the only code that edits scene nodes. GUI and
mouse callbacks (viser's thread pool and event loop) only post commands to the simulation.
"""

from __future__ import annotations

import numpy as np
import viser

from ..preview import COLLIDER_COLOR
from .geometry import (
    collider_meshes,
    icosphere,
    pick_along_ray,
    placed,
    plane_anchor,
    rotation_to_wxyz,
    xyzw_to_wxyz,
)
from .sim import MODES, PARAM_RANGES, Simulation

PINNED = (48, 48, 58)  # dark "nails", apart from any body colour
PICKED = (250, 215, 30)
MEMBER = (60, 170, 95)
HELD = (190, 60, 200)
GOAL = (200, 40, 200)
PLANE = (214, 219, 228)
# teal, as in the previews: apart from the palette, pins and the group colours
COLLIDER = tuple(int(round(255 * c)) for c in COLLIDER_COLOR)

# "Stiffness from" dropdown label -> Simulation parameter value.
STIFFNESS_LABELS = {"α/β (plain OP)": "alpha", "material (E, ν)": "material"}
LOG_E_RANGE = (3.0, 7.0)  # the E slider, log10 of Pa


class ViserRenderer:
    """Draws a :class:`Simulation` into a :class:`viser.ViserServer` and wires its GUI."""

    def __init__(self, server: viser.ViserServer, scene_names: list[str], *, lite: bool = False):
        self.server = server
        self.scene_names = list(scene_names)
        self.sim: Simulation | None = None
        self.nodes: dict[str, object] = {}
        self.gizmo = None
        self._gui_built = False
        self._last_readout = ""
        self._last_material_error = None
        self._color_key = None
        self._spheres = {1: icosphere(1), 2: icosphere(2)}
        server.scene.set_up_direction("+z")
        if lite:  # no shadows and no image-based light: several times cheaper in software GL
            server.scene.configure_environment_map(None)
            server.scene.configure_default_lights(True, cast_shadow=False)
            server.scene.add_light_hemisphere(
                "/opsim/sky", sky_color=(255, 255, 255), ground_color=(150, 150, 160), intensity=1.6
            )
        else:  # softer image-based light than viser's default, so that colours keep their hue
            server.scene.configure_environment_map("warehouse", environment_intensity=0.45)
        server.gui.configure_theme(control_width="medium", show_logo=False, show_share_button=False)

    # --- GUI ------------------------------------------------------------------------------
    def _build_gui(self, sim: Simulation) -> None:
        gui = self.server.gui
        post = sim.post
        self.readout = gui.add_markdown("starting…")
        with gui.add_folder("Simulation"):
            self.play_button = gui.add_button("Pause", icon=viser.Icon.PLAYER_PAUSE)
            self.step_button = gui.add_button("Step", icon=viser.Icon.PLAYER_TRACK_NEXT)
            self.reset_button = gui.add_button("Reset", icon=viser.Icon.REFRESH)
            self.frame_button = gui.add_button(
                "Frame bodies", icon=viser.Icon.FOCUS_CENTERED, hint="Aim the camera at the bodies"
            )
            # Dropdown label -> scene argument; a scene file given on the command line joins
            # the built-in scenes.
            self.scene_args = {name: name for name in self.scene_names}
            if sim.scene_arg not in self.scene_args.values():
                self.scene_args[f"{sim.scene_name} (file)"] = sim.scene_arg
            self.scene_dropdown = gui.add_dropdown(
                "Scene",
                list(self.scene_args),
                initial_value=self._scene_label(sim),
                hint="Built-in scenes",
            )
            self.description = gui.add_markdown("")
        p = sim.params
        with gui.add_folder("Material"):
            self.stiffness_dropdown = gui.add_dropdown(
                "Stiffness from",
                list(STIFFNESS_LABELS),
                initial_value=self._stiffness_label(p),
                hint="α of plain OP (position-based integrator), or Young's modulus E and "
                "Poisson's ratio ν (opsim.Material, physical integrator)",
            )
            self.e_slider = gui.add_slider(
                "log₁₀ E (Pa)",
                *LOG_E_RANGE,
                0.05,
                _log_e(p["E"]),
                hint="Young's modulus, 1 kPa to 10 MPa (material mode)",
            )
            self.e_number = gui.add_number(
                "E (Pa)",
                _round_e(p["E"]),
                min=PARAM_RANGES["E"][0],
                max=PARAM_RANGES["E"][1],
                step=1.0,
                hint="Young's modulus in Pa (material mode)",
            )
            self.nu_slider = gui.add_slider(
                "ν Poisson",
                *PARAM_RANGES["nu"],
                0.01,
                round(p["nu"], 2),
                hint="Poisson's ratio (material mode: the physical integrator's volume term)",
            )
            self.point_box = gui.add_checkbox(
                "As point particles",
                bool(p["point_particles"]),
                hint="On: material mode rebuilds oriented bodies as point particles, which the "
                "calibration is for; off: they keep their orientations",
            )
            self.material_note = gui.add_markdown("")
            self.sliders = {
                "alpha": gui.add_slider(
                    "α stiffness",
                    0.0,
                    1.0,
                    0.01,
                    round(p["alpha"], 2),
                    hint="Shape-matching stiffness α of every particle (in material mode: of the "
                    "bodies without a material)",
                ),
            }
            self.mode_dropdown = gui.add_dropdown(
                "Goal mode",
                MODES,
                initial_value=p["mode"],
                hint="Rigid, linear or quadratic (in material mode only for bodies without a material)",
            )
            self.sliders["beta"] = gui.add_slider(
                "β blend",
                0.0,
                1.0,
                0.01,
                round(p["beta"], 2),
                hint="Blend of the linear/quadratic goal (rebuilds the world)",
            )
        with gui.add_folder("Solver"):
            self.sliders["iterations"] = gui.add_slider(
                "Iterations", 1, 60, 1, p["iterations"], hint="Shape-matching rounds per step"
            )
            self.sliders["dt_ms"] = gui.add_slider(
                "dt (ms)", 1.0, 40.0, 0.1, round(p["dt"] * 1e3, 1), hint="Time step"
            )
            self.sliders["damping"] = gui.add_slider(
                "Damping (1/s)",
                0.0,
                10.0,
                0.05,
                round(p["damping"], 2),
                hint="Velocity damping rate",
            )
        with gui.add_folder("Show"):
            self.show_mesh = gui.add_checkbox("Mesh", True, hint="The skinned surface mesh")
            self.show_particles = gui.add_checkbox(
                "Particles", True, hint="Particles as their ellipsoids"
            )
            self.show_groups = gui.add_checkbox(
                "Groups of picked", True, hint="Members and goals of the picked particle's group"
            )
            self.show_pins = gui.add_checkbox("Pins", True)
            self.show_planes = gui.add_checkbox("Planes", True)
            self.show_colliders = gui.add_checkbox("Colliders", True)
        with gui.add_folder("Mouse"):
            gui.add_markdown(
                "Click a particle to pick it. Drag the body to pull a particle; "
                "drag empty space to orbit."
            )
            self.drag_grabs = gui.add_checkbox(
                "Drag grabs", True, hint="Left-drag on the body pulls the particle under it"
            )
            self.hold_gizmo = gui.add_checkbox(
                "Hold picked (gizmo)",
                False,
                hint="Pin the picked particle to a gizmo you can move",
            )
            self.clear_pick = gui.add_button("Clear pick")

        @self.play_button.on_click
        def _(_e) -> None:
            post(sim.toggle)

        @self.step_button.on_click
        def _(_e) -> None:
            post(self._single_step)

        @self.reset_button.on_click
        def _(_e) -> None:
            post(sim.reset)

        @self.frame_button.on_click
        def _(e) -> None:
            post(self._frame, [e.client] if e.client is not None else None)

        @self.clear_pick.on_click
        def _(_e) -> None:
            post(sim.pick, None)

        @self.scene_dropdown.on_update
        def _(e) -> None:
            if e.client is not None:
                post(sim.load, self.scene_args[self.scene_dropdown.value])

        @self.mode_dropdown.on_update
        def _(e) -> None:
            if e.client is not None:
                post(sim.set_param, "mode", self.mode_dropdown.value)

        @self.stiffness_dropdown.on_update
        def _(e) -> None:
            if e.client is not None:
                value = STIFFNESS_LABELS[self.stiffness_dropdown.value]
                post(sim.set_param, "stiffness_from", value)
                post(self._update_material_widgets)

        @self.e_slider.on_update
        def _(e) -> None:
            if e.client is not None:
                post(self._set_e, 10.0 ** float(self.e_slider.value), "slider")

        @self.e_number.on_update
        def _(e) -> None:
            if e.client is not None:
                post(self._set_e, float(self.e_number.value), "number")

        @self.nu_slider.on_update
        def _(e) -> None:
            if e.client is not None:
                post(sim.set_param, "nu", float(self.nu_slider.value))

        @self.point_box.on_update
        def _(e) -> None:
            if e.client is not None:
                post(sim.set_param, "point_particles", bool(self.point_box.value))
                post(self._update_material_widgets)

        def slider_callback(key: str, handle):
            name, scale = ("dt", 1e-3) if key == "dt_ms" else (key, 1.0)

            def cb(e) -> None:
                if e.client is not None:
                    post(sim.set_param, name, float(handle.value) * scale)

            handle.on_update(cb)

        for key, handle in self.sliders.items():
            slider_callback(key, handle)

        for box in (
            self.show_mesh,
            self.show_particles,
            self.show_pins,
            self.show_planes,
            self.show_colliders,
        ):
            box.on_update(lambda _e: post(self._apply_visibility))
        self.show_groups.on_update(lambda _e: post(self._mark_dirty))
        self.drag_grabs.on_update(lambda _e: post(self._bind_drags))
        self.hold_gizmo.on_update(lambda _e: post(self._update_gizmo))

        @self.server.scene.on_click()
        async def _(event) -> None:
            post(self._pick_ray, event.ray_origin, event.ray_direction)

        self._gui_built = True

    @staticmethod
    def _stiffness_label(params: dict) -> str:
        return next(k for k, v in STIFFNESS_LABELS.items() if v == params["stiffness_from"])

    def _set_e(self, value: float, source: str) -> None:
        """E from the slider or the number field (simulation thread): set it, then move the
        other control along (never the one being edited)."""
        self.sim.set_param("E", value)
        if source == "slider":
            self.e_number.value = _round_e(value)
        else:
            self.e_slider.value = _log_e(value)
        self._update_material_note(self.sim.material_status())

    def _update_material_widgets(self) -> None:
        """Enable the material controls that act now (simulation thread)."""
        sim = self.sim
        on = sim.material_mode
        self.e_slider.disabled = not on
        self.e_number.disabled = not on
        self.point_box.disabled = not on
        self.nu_slider.disabled = not on
        self._update_material_note(sim.material_status())

    def _update_material_note(self, status: dict) -> None:
        text = _material_note(status, self.sim.params, self.sim.world)
        if text != self.material_note.content:
            self.material_note.content = text
        error = status.get("error")
        if error and error != self._last_material_error:
            names = ", ".join(r["name"] for r in status["bodies"] if r.get("error"))
            message = (
                f"{names} refused E = {_pa(self.sim.params['E'])}, ν = "
                f"{self.sim.params['nu']:.2f} and keep their last stiffness. See Material."
            )
            for client in list(self.server.get_clients().values()):
                try:
                    client.add_notification(
                        "Material refused", message, color="yellow", auto_close_seconds=8.0
                    )
                except Exception:  # a client that left meanwhile
                    pass
        self._last_material_error = error

    def _scene_label(self, sim: Simulation) -> str | None:
        return next((k for k, v in self.scene_args.items() if v == sim.scene_arg), None)

    def _single_step(self) -> None:
        sim = self.sim
        sim.pause()
        sim.step(1)

    def _mark_dirty(self) -> None:
        self.sim._dirty = True

    def _sync_gui(self, sim: Simulation) -> None:
        p = sim.params
        self.sliders["alpha"].value = round(p["alpha"], 2)
        self.sliders["beta"].value = round(p["beta"], 2)
        self.sliders["iterations"].value = int(p["iterations"])
        self.sliders["dt_ms"].value = round(p["dt"] * 1e3, 1)
        self.sliders["damping"].value = round(p["damping"], 2)
        self.mode_dropdown.value = p["mode"]
        self.stiffness_dropdown.value = self._stiffness_label(p)
        self.e_slider.value = _log_e(p["E"])
        self.e_number.value = _round_e(p["E"])
        self.nu_slider.value = round(p["nu"], 2)
        self.point_box.value = bool(p["point_particles"])
        label = self._scene_label(sim)
        if label is not None:
            self.scene_dropdown.value = label

    # --- renderer interface (simulation thread) -------------------------------------------
    def on_scene(self, sim: Simulation) -> None:
        self.sim = sim
        if not self._gui_built:
            self._build_gui(sim)
        else:
            self._sync_gui(sim)
        for handle in self.nodes.values():
            handle.remove()
        self.nodes.clear()
        if self.gizmo is not None:
            self.gizmo.remove()
            self.gizmo = None
        self.hold_gizmo.value = False
        self._color_key = None
        w = sim.world
        self._base_colors = np.zeros((w.num_particles, 3), np.uint8)
        for h, c in zip(sim.scene.handles, sim.scene.colors):
            self._base_colors[h.slice] = c
        self.description.content = sim.scene.description
        self._update_material_widgets()
        scene = self.server.scene
        pos = w.positions
        self._measure(pos, w.radii)
        shapes = collider_meshes(sim.scene.spec, self.extent)
        # Frame the colliders too (not infinite planes: they have no size).
        finite = [
            placed(v, *w.collider_pose(k))
            for k, (v, _f) in enumerate(shapes)
            if not (
                w.colliders[k]["kind"] == "plane"
                and not sim.scene.spec.colliders[k].primitive.get("size")
            )
        ]
        if finite:
            self._measure(np.vstack([pos, *finite]), w.radii)
        for k, (normal, offset, _friction) in enumerate(w.planes):
            size = max(6.0 * self.extent, 4.0)
            self.nodes[f"plane{k}"] = scene.add_grid(
                f"/opsim/planes/{k}",
                width=size,
                height=size,
                cell_size=_nice_cell(size / 20),
                section_size=_nice_cell(size / 4),
                plane_color=PLANE,
                plane_opacity=1.0,
                shadow_opacity=0.2,
                position=plane_anchor(normal, offset, self.center),
                wxyz=rotation_to_wxyz(normal),
            )
        self._moving = []
        for k, (verts, faces) in enumerate(shapes):
            p, q = w.collider_pose(k)
            self.nodes[f"collider{k}"] = scene.add_mesh_simple(
                f"/opsim/colliders/{k}",
                vertices=verts,
                faces=faces,
                color=COLLIDER,
                side="double",
                position=np.asarray(p, float),
                wxyz=xyzw_to_wxyz(np.asarray(q, float)[None])[0],
            )
            if w.colliders[k]["motion"] != "fixed":
                self._moving.append(k)
        for i, skin in enumerate(sim.scene.skins):
            if skin is None:
                continue
            self.nodes[f"skin{i}"] = scene.add_mesh_simple(
                f"/opsim/skin/{i}",
                vertices=np.asarray(skin.deform(w), np.float32),
                faces=np.asarray(skin.faces, np.uint32),
                color=sim.scene.colors[i],
                side="double",
            )
        # Smoother spheres while the triangle count stays modest.
        self._sphere = self._spheres[2 if w.num_particles <= 4000 else 1]
        verts, faces = self._sphere
        self.nodes["particles"] = scene.add_batched_meshes_simple(
            "/opsim/particles",
            vertices=verts,
            faces=faces,
            batched_wxyzs=xyzw_to_wxyz(w.orientations),
            batched_positions=pos,
            batched_scales=w.radii,
            batched_colors=self._colors(sim),
            lod="off",
        )
        self.has_skin = any(s is not None for s in sim.scene.skins)
        if self.has_skin:
            self.show_particles.value = False
        self._radii = w.radii
        self._pin_handle = None
        self._group_handles = None
        self._bind_drags()
        self._apply_visibility()
        self._aim_camera(list(self.server.get_clients().values()), initial=True)

    def _measure(self, pos, radii) -> None:
        """Centre and size (bounding-box diagonal, at least 1.2 m) of the bodies."""
        lo, hi = pos.min(axis=0), pos.max(axis=0)
        self.center = 0.5 * (lo + hi)
        self.extent = float(max(np.linalg.norm(hi - lo), 4.0 * radii.max(), 1.2))

    def _frame(self, clients=None) -> None:
        """Aim the camera of ``clients`` (default: all) at where the bodies are now."""
        self._measure(self.sim.world.positions, self._radii)
        if clients is None:
            clients = list(self.server.get_clients().values())
        self._aim_camera(clients, initial=True)

    def _aim_camera(self, clients, initial: bool = False) -> None:
        # From the front right, a little above; the scene's bounding sphere fills about half
        # the height, nudged left of the control panel.
        back = np.array([0.55, -0.8, 0.4])
        back /= np.linalg.norm(back)
        right = np.cross(-back, [0.0, 0.0, 1.0])
        right /= np.linalg.norm(right)
        target = self.center + 0.18 * self.extent * right
        eye = target + 0.8 * self.extent * back
        if initial:
            self.server.initial_camera.position = eye
            self.server.initial_camera.look_at = target
        for client in clients:
            try:
                client.camera.position = eye
                client.camera.look_at = target
            except Exception:  # a client that left meanwhile
                pass

    def _colors(self, sim: Simulation) -> np.ndarray:
        w = sim.world
        colors = self._base_colors.copy()
        colors[w.pinned] = PINNED
        if sim.picked is not None and self._groups_on():
            k = sim.own_group(sim.picked)
            if k is not None:
                colors[sim.group_members(k)] = MEMBER
        for i in sim.held().values():
            colors[i] = HELD
        if sim.picked is not None:
            colors[sim.picked] = PICKED
        return colors

    def _groups_on(self) -> bool:
        return bool(self.show_groups.value)

    def _apply_visibility(self) -> None:
        if self.sim is not None:  # bring hidden nodes up to date before they show
            self._draw_body(self.sim, self.sim.world.positions, force=True)
        for key, node in self.nodes.items():
            if key.startswith("skin"):
                node.visible = bool(self.show_mesh.value)
            elif key.startswith("plane"):
                node.visible = bool(self.show_planes.value)
            elif key.startswith("collider"):
                node.visible = bool(self.show_colliders.value)
        self.nodes["particles"].visible = bool(self.show_particles.value) or not self.has_skin
        if self.sim is not None:
            self.sim._dirty = True

    def _bind_drags(self) -> None:
        sim = self.sim
        for key, node in self.nodes.items():
            if key == "particles" or key.startswith("skin"):
                node.remove_drag_callback("all")
                if self.drag_grabs.value:
                    node.on_drag("left")(self._drag_callback(sim, key == "particles"))

    def _drag_callback(self, sim: Simulation, instanced: bool):
        async def cb(event) -> None:
            if event.phase == "start":
                index = event.instance_index if instanced else None
                sim.post(self._grab, index, event.start_position)
            elif event.phase == "update":
                sim.post(sim.move_hold, "mouse", event.end_position)
            else:
                sim.post(sim.release, "mouse")

        return cb

    def _grab(self, index, point) -> None:
        sim = self.sim
        pos = sim.world.positions
        if index is None or not 0 <= index < len(pos):
            d = pos - np.asarray(point, float)
            index = int(np.argmin(np.einsum("ij,ij->i", d, d)))
        sim.hold("mouse", int(index), point)
        sim.pick(int(index))

    def _pick_ray(self, origin, direction) -> None:
        sim = self.sim
        if sim.held().get("mouse") is not None:
            return
        w = sim.world
        sim.pick(pick_along_ray(w.positions, w.radii, origin, direction))
        self._update_gizmo()

    def _update_gizmo(self) -> None:
        sim = self.sim
        want = bool(self.hold_gizmo.value) and sim.picked is not None
        if not want:
            sim.release("gizmo")
            if self.gizmo is not None:
                self.gizmo.remove()
                self.gizmo = None
            return
        index = sim.picked
        if sim.held().get("gizmo") != index:
            sim.hold("gizmo", index)
        x = sim.world.positions[index]
        if self.gizmo is None:
            self.gizmo = self.server.scene.add_transform_controls(
                "/opsim/gizmo",
                scale=max(0.25 * self.extent, 0.05),
                disable_rotations=True,
                position=x,
            )

            @self.gizmo.on_update
            async def _(event) -> None:
                sim.post(sim.move_hold, "gizmo", np.asarray(event.target.position, float))
        else:
            self.gizmo.position = x

    def on_frame(self, sim: Simulation) -> None:
        w = sim.world
        pos = w.positions
        scene = self.server.scene
        with self.server.atomic():
            for k in self._moving:  # scripted colliders move with the world's clock
                p, q = w.collider_pose(k)
                node = self.nodes[f"collider{k}"]
                node.position = np.asarray(p, float)
                node.wxyz = xyzw_to_wxyz(np.asarray(q, float)[None])[0]
            self._draw_body(sim, pos)
            self._draw_pins(scene, pos, w.pinned)
            self._draw_groups(scene, sim, pos)

    def _draw_body(self, sim: Simulation, pos, force: bool = False) -> None:
        """Update the visible skins and particles (all of them with ``force``)."""
        w = sim.world
        for i, skin in enumerate(sim.scene.skins):
            node = self.nodes.get(f"skin{i}")
            if node is not None and (node.visible or force):
                node.vertices = np.asarray(skin.deform(w), np.float32)
        particles = self.nodes["particles"]
        if particles.visible or force:
            particles.batched_positions = pos.astype(np.float32)
            particles.batched_wxyzs = xyzw_to_wxyz(w.orientations).astype(np.float32)
            key = (sim.picked, self._groups_on(), tuple(sim.held().values()), w.pinned.tobytes())
            if key != self._color_key:
                particles.batched_colors = self._colors(sim)
                self._color_key = key

    def _draw_pins(self, scene, pos, pinned) -> None:
        show = bool(self.show_pins.value) and pinned.any()
        if not show:
            if self._pin_handle is not None:
                self._pin_handle.remove()
                self._pin_handle = None
            return
        r = 1.35 * self._radii[pinned].max(axis=1)
        n = int(pinned.sum())
        wxyz = np.tile(np.array([1.0, 0.0, 0.0, 0.0], np.float32), (n, 1))
        if self._pin_handle is None or len(self._pin_handle.batched_positions) != n:
            if self._pin_handle is not None:
                self._pin_handle.remove()
            verts, faces = self._sphere
            self._pin_handle = scene.add_batched_meshes_simple(
                "/opsim/pins",
                vertices=verts,
                faces=faces,
                batched_wxyzs=wxyz,
                batched_positions=pos[pinned],
                batched_scales=r,
                batched_colors=PINNED,
                lod="off",
            )
        else:
            self._pin_handle.batched_positions = pos[pinned].astype(np.float32)

    def _draw_groups(self, scene, sim: Simulation, pos) -> None:
        k = None
        if sim.picked is not None and self._groups_on():
            k = sim.own_group(sim.picked)
        # The picked body's skin turns see-through while its group shows: the group is inside.
        body = None if k is None else sim.body_of(sim.picked)
        for i in range(len(sim.scene.skins)):
            node = self.nodes.get(f"skin{i}")
            opacity = 0.35 if i == body else None
            if node is not None and node.opacity != opacity:
                node.opacity = opacity
        if k is None:
            if self._group_handles is not None:
                for h in self._group_handles[1:]:
                    h.remove()
                self._group_handles = None
            return
        members = sim.group_members(k)
        _, _, goals = sim.world.goal_maps()
        g = np.asarray(goals, np.float32)[sim.group_slice(k)]
        x = pos[members].astype(np.float32)
        segs = np.stack([x, g], axis=1)
        if self._group_handles is not None and self._group_handles[0] != (k, sim.picked):
            for h in self._group_handles[1:]:
                h.remove()
            self._group_handles = None
        if self._group_handles is None:
            r = float(self._radii.max())
            colors = np.tile(np.array(MEMBER, np.uint8), (len(members), 1))
            colors[members == sim.picked] = PICKED
            cloud = {"point_shape": "circle", "precision": "float32"}
            self._group_handles = (
                (k, sim.picked),
                scene.add_line_segments("/opsim/groups/pull", segs, GOAL, thickness=0.25 * r),
                scene.add_point_cloud("/opsim/groups/goals", g, GOAL, point_size=0.6 * r, **cloud),
                scene.add_point_cloud(
                    "/opsim/groups/members", x, colors, point_size=0.9 * r, **cloud
                ),
            )
        else:
            _, pull, goal_pts, member_pts = self._group_handles
            pull.points = segs
            goal_pts.points = g
            member_pts.points = x

    def on_stats(self, sim: Simulation, stats: dict) -> None:
        label = "Pause" if sim.playing else "Play"
        if self.play_button.label != label:
            self.play_button.label = label
            self.play_button.icon = (
                viser.Icon.PLAYER_PAUSE if sim.playing else viser.Icon.PLAYER_PLAY
            )
        state = "running" if sim.playing else "paused"
        text = (
            f"**{stats['scene']}** · {state} · t = {stats['time']:.2f} s · "
            f"step {stats['steps']}  \n"
            f"{stats['fps']:.0f} fps · step {stats['step_ms']:.2f} ms · "
            f"×{stats['realtime']:.2f} real time  \n"
            f"energy {stats['energy']:.3g} J (kinetic {stats['kinetic_energy']:.3g} J)  \n"
            f"{stats['num_particles']} particles · {stats['num_groups']} groups"
        )
        if sim.picked is not None:
            text += f" · picked {sim.picked}"
        if sim.error:
            text += f"  \n⚠ {sim.error}"
        if text != self._last_readout:
            self.readout.content = text
            self._last_readout = text
        self._update_material_note(stats["material"])

    def on_error(self, sim: Simulation, message: str) -> None:
        for client in list(self.server.get_clients().values()):
            try:
                client.add_notification("opsim", message, color="red", auto_close_seconds=8.0)
            except Exception:  # a client that left meanwhile
                pass


def _log_e(E: float) -> float:
    """The E slider's position: log10 E, rounded to its step and kept on the track."""
    lo, hi = LOG_E_RANGE
    return round(min(max(float(np.log10(E)), lo), hi), 2)


def _round_e(E: float) -> float:
    """E to three significant digits (the number field)."""
    return float(f"{E:.3g}")


def _pa(E: float | None) -> str:
    if E is None:
        return "–"
    for unit, scale in (("MPa", 1e6), ("kPa", 1e3)):
        if E >= scale:
            return f"{E / scale:.3g} {unit}"
    return f"{E:.3g} Pa"


def _material_note(status: dict, params: dict, world) -> str:
    """The Material folder's note: what takes the material and what it gives, body by body."""
    rows = status["bodies"]
    if status["stiffness_from"] != "material":
        able = [r["name"] for r in rows if r["reason"] is None]
        if not able:
            return "E, ν: no body here can take a material (α applies)."
        return (
            f"**plain OP** (position-based, α). Material mode (physical integrator) "
            f"applies to: {', '.join(able)}."
        )
    head = (
        f"**physical integrator** ({world.scheme}) · controls: E = {_pa(params['E'])}, "
        f"ν = {params['nu']:.2f}"
    )
    lines = []
    for r in rows:
        name = r["name"]
        if not r["material"]:
            lines.append(
                f"- {name}: no material, default k = {r.get('k', 0):.4g} 1/s² ({r['reason']})"
            )
            continue
        text = f"E = {_pa(r['E'])}, ν = {r['nu']:.2f}, ρ = {r['density']:.4g} kg/m³ → k = {r['k']:.4g} 1/s²"
        if r.get("error"):
            text = f"⚠ refused, keeps k = {r['k']:.4g} 1/s²"
        if r.get("note"):
            text += f" ({r['note']})"
        lines.append(f"- {name}: {text}")
    parts = [head, "\n".join(lines)]
    if status.get("error"):
        parts.append(f"⚠ {status['error']}")
    return "\n\n".join(parts)


def _nice_cell(x: float) -> float:
    """Round up to 1, 2 or 5 × a power of ten."""
    e = 10.0 ** np.floor(np.log10(x))
    for m in (1.0, 2.0, 5.0, 10.0):
        if m * e >= x:
            return float(m * e)
    return float(10 * e)


__all__ = ["ViserRenderer"]
