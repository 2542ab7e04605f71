"""How a stud run drives its stud wall: the interface the run loop calls, and the
kinematic (rigid, uncoupled) bracket that implements it.

The run loop (:mod:`studsim.stud_run`) knows phases, records and checkpoints; a driver
knows what the stud wall is and how the DEM advances with it.  :class:`KinematicDriver`
is ``coupling.scheme = "none"``: the bracket mesh as a rigid wall whose motion is
prescribed (Yade's TranslationEngine / RotationEngine), the DEM advanced as it is.  The
staggered DEM-FEM loop (:class:`coupling.staggered.StaggeredDriver`, schemes ``rigid``,
``explicit`` and ``implicit``) implements the same hooks.
"""
from __future__ import annotations

from dem.scene import Records, Scene
from geometry.mesh import SurfaceMesh


class KinematicDriver:
    """The stud wall as a rigid, kinematically driven mesh (``mesh``: the bracket's DEM wall,
    points [m], tips at z = 0)."""

    checkpointable = True
    #: the run loop may end a chunk at any step (it ends them on the field frames' times)
    free_chunks = True
    #: steps of earlier chunks that the last :meth:`run` redid (a coupled rewind); the run
    #: loop drops that many of its records
    dropped_steps = 0
    rewound_to_s = None

    def __init__(self, mesh: SurfaceMesh):
        self.mesh = mesh

    def add_walls(self, scene: Scene, material: int, tip_z_m: float) -> int:
        """Add the stud wall (material id ``material``) with its tips at ``tip_z_m``; its id."""
        w = scene.add_wall(self.mesh, material, name="studs", pivot=(0.0, 0.0, 0.0))
        scene.move_wall(w, (0.0, 0.0, tip_z_m))
        return w

    def chunk(self, k: int) -> int:
        """The number of steps the next :meth:`run` should take when the loop offers k."""
        return k

    def run(self, scene: Scene, wall: int, k: int) -> Records:
        return scene.run(k)

    def phase_started(self, fresh: bool = True):
        """A phase (a new wall motion) starts; ``fresh``: from its first step (False: a resume
        within it)."""

    def finish(self, summary: dict) -> dict:
        """Called once after the last step: adds its keys to ``summary`` and returns the
        driver's own outputs, ``{file name: {column or array name: array}}`` (``.csv`` files
        are tables of equal-length columns, ``.npz`` files arrays), for the run loop to write."""
        return {}

    def state(self):
        """The driver's own state for a checkpoint (picklable), or None."""
        return None

    def load_state(self, state):
        """Continue from :meth:`state` (after the scene's checkpoint was loaded)."""
