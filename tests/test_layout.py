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


# -- the compiler package (fccbf_jax.jaxc, issue 29) --------------------------------------------------------

import ast  # noqa: E402
import pathlib  # noqa: E402

PACKAGE = pathlib.Path(__file__).parents[1] / "fccbf_jax"
PHYSICS = ("control", "robots", "sim", "deploy", "apps", "environment", "scenarios", "linalg", "struct", "files",
           "status")


def _imports(path: pathlib.Path):
    """``(module, names)`` of every import in ``path``, relative ones resolved against the package."""
    tree = ast.parse(path.read_text())
    here = path.relative_to(PACKAGE.parent).with_suffix("").parts
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                yield a.name, []
        elif isinstance(node, ast.ImportFrom):
            base = here[:len(here) - node.level] if node.level else ()
            mod = ".".join([*base, *(node.module.split(".") if node.module else [])])
            yield mod, [a.name for a in node.names]


def test_the_compiler_package_imports_nothing_of_the_physics():
    files = sorted((PACKAGE / "jaxc").glob("*.py"))
    assert {f.stem for f in files} >= {"codegen", "vector_c", "kernels", "lanes", "fused", "ffi", "cuda", "cache"}
    for f in files:
        for mod, names in _imports(f):
            if mod.startswith("fccbf_jax") and not mod.startswith("fccbf_jax.jaxc"):
                assert mod == "fccbf_jax.validation" or (mod == "fccbf_jax" and names == ["validation"]), (f.name, mod)
            # no private name crosses a module boundary inside the package either
            if mod.startswith("fccbf_jax.jaxc"):
                assert not [n for n in names if n.startswith("_")], (f.name, mod, names)


def test_the_physics_uses_only_the_compilers_public_names():
    import fccbf_jax.jaxc as jaxc

    public = set(jaxc.__all__)
    for layer in ("control", "robots"):
        for f in (PACKAGE / layer).glob("*.py"):
            assert not [m for m, _ in _imports(f) if m.startswith("fccbf_jax.jaxc")], f   # never imported there
    for f in [*PACKAGE.glob("*.py"), *(p for layer in PHYSICS if (PACKAGE / layer).is_dir()
                                       for p in (PACKAGE / layer).glob("*.py"))]:
        for mod, names in _imports(f):
            if f.parent.name == "sim":
                assert not mod.startswith("fccbf_jax.deploy"), (f, mod)    # the layers run one way
            if mod.startswith("fccbf_jax.jaxc"):
                assert mod == "fccbf_jax.jaxc" and set(names) <= public, (f, mod, names)


def test_the_one_private_jax_import_is_isolated_and_still_works():
    """``jax._src`` appears once in the compiler package, in ``fused._dce`` (JAX's dead-code elimination has
    no public name); if JAX moves it this fails instead of the fused loops silently keeping dead code."""
    import jax
    import jax.numpy as jnp

    from fccbf_jax.jaxc.fused import _dce

    hits = [(f.name, line) for f in (PACKAGE / "jaxc").glob("*.py") for line in f.read_text().splitlines()
            if "jax._src" in line and not line.lstrip().startswith("#")]
    assert len(hits) == 1 and hits[0][0] == "fused.py", hits
    closed = jax.make_jaxpr(lambda x: (jnp.sin(x) * 2.0, x + 1.0)[1])(1.0)
    assert len(_dce(closed).jaxpr.eqns) < len(closed.jaxpr.eqns)


def test_the_old_compiler_module_names_still_import_with_a_deprecation_warning():
    import importlib
    import sys

    import pytest

    import fccbf_jax.jaxc as jaxc

    for name, attr in (("fccbf_jax.sim.fused", "fused_loop"), ("fccbf_jax.deploy.codegen", "c_module"),
                       ("fccbf_jax.lanes", "batch_minor")):
        sys.modules.pop(name, None)
        with pytest.warns(DeprecationWarning, match="fccbf_jax.jaxc"):
            mod = importlib.import_module(name)
        assert getattr(mod, attr) is getattr(jaxc, attr)


def test_the_packages_named_in_pyproject_are_every_package_and_tuning_installs_as_fccbf_tuning():
    import importlib
    import sys
    import tomllib

    import pytest

    root = PACKAGE.parent
    conf = tomllib.loads((root / "pyproject.toml").read_text())
    listed = set(conf["tool"]["setuptools"]["packages"])
    found = {".".join(p.parent.relative_to(root).parts) for p in (root / "fccbf_jax").rglob("__init__.py")}
    assert found <= listed and {"fccbf_tuning", "tuning"} <= listed, sorted(found - listed)
    assert conf["tool"]["setuptools"]["package-dir"] == {"fccbf_tuning": "tuning"}
    assert conf["project"]["scripts"]["fccbf-tune"] == "fccbf_tuning.cli:main"
    mod = importlib.import_module("fccbf_tuning")   # the folder tuning/, or (not editable) a copy of its modules
    here = pathlib.Path(mod.__file__).parent
    assert hasattr(mod, "TuningProblem")
    assert here.name == "tuning" or {p.name for p in here.glob("*.py")} == {p.name for p in (root / "tuning").glob("*.py")}
    sys.modules.pop("tuning", None)
    with pytest.warns(DeprecationWarning, match="fccbf_tuning"):
        importlib.import_module("tuning")
