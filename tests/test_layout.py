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


def test_the_presets_are_the_librarys_not_the_applications():
    """fj.paper_scenario and fj.simulate live in fccbf_jax.scenarios: the library's front door loads no
    application module (fccbf_jax.apps.scenarios is a name kept for old imports)."""
    loaded = _modules_after("import fccbf_jax as fj; fj.paper_scenario, fj.simulate, fj.CONTROLLERS")
    assert "fccbf_jax.scenarios" in loaded
    assert not any(m.startswith("fccbf_jax.apps") for m in loaded), sorted(loaded)
    loaded = _modules_after("from fccbf_jax.apps.scenarios import paper_scenario, CONTROLLERS, TOOL_DOWN")
    assert "fccbf_jax.scenarios" in loaded
