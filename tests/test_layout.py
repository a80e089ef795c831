"""The package's layers: the controller side loads no robot model, simulator or application."""

import subprocess
import sys
import textwrap


def _modules_after(statement: str) -> set:
    code = textwrap.dedent(f"""
        import sys
        {statement}
        print("\\n".join(sorted(m for m in sys.modules if m.startswith(("fccbf_jax", "mujoco", "matplotlib")))))
    """)
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    return set(out.stdout.split())


def test_the_controller_package_loads_no_robot_model():
    loaded = _modules_after("import fccbf_jax.control as c; c.controller_step, c.TaskState")
    assert "fccbf_jax.control.controller" in loaded  # the check would see a robot module if one were loaded
    leaked = {m for m in loaded if m.startswith(("fccbf_jax.robots", "fccbf_jax.sim", "fccbf_jax.apps",
                                                  "fccbf_jax.deploy", "mujoco", "matplotlib"))}
    assert not leaked, f"importing the controller loaded {sorted(leaked)}"


def test_the_top_level_names_load_their_layer_on_first_use():
    loaded = _modules_after("import fccbf_jax as fj; fj.ControllerParams")
    assert "fccbf_jax.control.controller" in loaded and not any(m.startswith("fccbf_jax.robots") for m in loaded)
    loaded = _modules_after("import fccbf_jax as fj; fj.puma560")
    assert "fccbf_jax.robots.models" in loaded and not any(m.startswith("fccbf_jax.control") for m in loaded)
