"""The MJX simulator: robot, scene, keypose executor, cameras, tasks, rollouts, datasets."""

import contextlib as _contextlib
import io as _io

# mujoco.mjx prints a notice to stdout when Warp is not installed; import it once here, quietly,
# so that command-line output (whose last line is JSON) stays clean.
with _contextlib.redirect_stdout(_io.StringIO()):
    from mujoco import mjx as _mjx  # noqa: F401
