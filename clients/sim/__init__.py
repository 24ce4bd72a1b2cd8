"""robosuite simulator side: environment construction, seeding, cameras, point clouds and
scripted experts."""

from clients.sim.rendering import configure_gl

# Before any submodule imports robosuite/mujoco: MUJOCO_GL=egl unless the user chose one.
configure_gl()
