"""OpenGL only for frames: training and the league run without it; the backend is chosen on the first frame.

A machine without any OpenGL library is simulated by a stand-in ``OpenGL`` package on
``PYTHONPATH`` that fails on import exactly as PyOpenGL does when its library is missing
(``AttributeError: 'NoneType' object has no attribute 'glGetError'``).
"""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from envs import render, scene
from envs.render import AUTOMATIC, OffscreenRenderer, RenderBackendError, choose_backend
from league import replay

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GL_LIBRARIES = ("libGL.", "libGLX", "libEGL", "libOSMesa")


@pytest.fixture
def no_opengl(tmp_path):
    """A PYTHONPATH whose ``OpenGL`` fails as PyOpenGL does on a machine without its library."""
    package = tmp_path / "no-gl" / "OpenGL"
    package.mkdir(parents=True)
    (package / "__init__.py").write_text("raise AttributeError(\"'NoneType' object has no attribute 'glGetError'\")\n")
    return str(tmp_path / "no-gl")


def run_python(code: str, python_path: str | None = None, **env_overrides) -> subprocess.CompletedProcess:
    """``code`` in a fresh interpreter, in the repository, with ``MUJOCO_GL`` unset unless given."""
    env = {k: v for k, v in os.environ.items() if k not in ("MUJOCO_GL", "PYOPENGL_PLATFORM", "DISPLAY")}
    env["PYTHONPATH"] = os.pathsep.join(p for p in (python_path, ROOT) if p)
    env.update(env_overrides)
    return subprocess.run(
        [sys.executable, "-c", textwrap.dedent(code)], env=env, cwd=ROOT, capture_output=True, text=True, timeout=300
    )


@pytest.mark.multiprocess
def test_training_and_the_league_run_with_no_opengl_and_load_none(no_opengl, tmp_path):
    league = tmp_path / "league"
    code = f"""
        import json, sys
        import envs, envs.sumo_ant_v0, envs.vector
        import selfplay.distributed, selfplay.trainer
        import league.ratings, league.replay, league.tournament
        import services.league_service
        from selfplay.train import main as train
        from league.ratings import main as ratings
        from league.tournament import main as tournament

        # A training run of one update, a tournament of its snapshot against a reference player, the ratings.
        assert train(["--local", "--num-envs", "2", "--horizon", "64", "--minibatches", "2", "--epochs", "1",
                      "--total-steps", "128", "--league", {str(league)!r}, "--run-id", "no-gl"]) == 0
        assert tournament(["--run", "no-gl", "--opponent", "still", "--games", "2", "--max-steps", "20",
                           "--league", {str(league)!r}]) == 0
        assert ratings(["--league", {str(league)!r}]) == 0
        gl_modules = sorted(m for m in sys.modules if m.split(".")[0] == "OpenGL" or m in ("mujoco.egl", "mujoco.osmesa"))
        maps = open("/proc/self/maps").read()
        gl_libraries = sorted({{line.split()[-1] for line in maps.splitlines()
                                if any(name in line.rsplit("/", 1)[-1] for name in {GL_LIBRARIES!r})}})
        print(json.dumps({{"modules": gl_modules, "libraries": gl_libraries}}))
    """
    done = run_python(code, no_opengl)
    assert done.returncode == 0, done.stdout + done.stderr
    loaded = json.loads(done.stdout.strip().splitlines()[-1])
    assert loaded == {"modules": [], "libraries": []}
    assert (league / "no-gl" / "snapshots" / "step-000000000128.arrow").exists()
    assert list((league / "tournaments").glob("*.parquet")) and (league / "ratings.png").exists()


@pytest.mark.multiprocess
def test_without_mujoco_gl_a_frame_is_drawn_with_a_backend_that_works_here():
    done = run_python("""
        from envs import sumo_ant_v0
        env = sumo_ant_v0.parallel_env(render_mode="rgb_array", render_width=64, render_height=48)
        env.reset(seed=0)
        frame = env.render()
        print(env._renderer._renderer.backend, frame.shape, frame.dtype, int(frame.std() > 5))
    """)
    assert done.returncode == 0, done.stderr
    backend, shape = done.stdout.split(" ", 1)
    assert backend in AUTOMATIC and shape.strip() == "(48, 64, 3) uint8 1"


@pytest.mark.multiprocess
def test_with_no_opengl_a_frame_asked_for_names_the_fix(no_opengl):
    done = run_python(
        """
        from envs import sumo_ant_v0
        env = sumo_ant_v0.parallel_env(render_mode="rgb_array", render_width=64, render_height=48)
        env.reset(seed=0)
        env.render()
    """,
        no_opengl,
    )
    assert done.returncode != 0
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("envs.render.RenderBackendError: no OpenGL backend can render offscreen here")
    assert "libosmesa6" in last and "make system-deps" in last and "MUJOCO_GL=egl" in last


@pytest.mark.multiprocess
def test_a_mujoco_gl_whose_library_is_missing_is_explained_at_import(no_opengl):
    done = run_python("import envs", no_opengl, MUJOCO_GL="osmesa")
    assert done.returncode != 0
    last = done.stderr.strip().splitlines()[-1]
    assert last.startswith("ImportError: MUJOCO_GL=osmesa makes MuJoCo load that OpenGL backend at import")
    assert "libosmesa6" in last and "unset MUJOCO_GL" in last


def test_the_backend_is_the_users_else_egl_else_osmesa_else_an_error():
    tried = []

    def works_if(*good):
        def works(backend):
            tried.append(backend)
            return None if backend in good else f"{backend} is missing"

        return works

    assert choose_backend("osmesa", works_if()) == "osmesa" and tried == []  # the user's, untried
    assert choose_backend(" EGL ", works_if()) == "egl"
    assert choose_backend("1", works_if()) == "glfw"  # what MuJoCo makes of it on Linux
    assert choose_backend(None, works_if("egl", "osmesa")) == "egl" and tried == ["egl"]
    tried.clear()
    assert choose_backend("", works_if("osmesa")) == "osmesa" and tried == ["egl", "osmesa"]
    with pytest.raises(RenderBackendError, match=r"egl: egl is missing; osmesa: osmesa is missing.*libosmesa6"):
        choose_backend(None, works_if())
    with pytest.raises(RenderBackendError, match="turns rendering off"):
        choose_backend("disable", works_if("egl"))
    with pytest.raises(RenderBackendError, match="not a backend of MuJoCo"):
        choose_backend("vulkan", works_if("egl"))


def test_a_frame_larger_than_the_offscreen_buffer_is_refused_before_any_opengl():
    model = scene.compile_scene()
    with pytest.raises(ValueError, match="larger than the model's offscreen buffer"):
        OffscreenRenderer(model, model.vis.global_.offwidth + 1, 10)


def test_a_backend_whose_library_fails_at_its_first_context_names_the_fix(monkeypatch, tmp_path, capsys):
    class Missing:  # PyOpenGL loads its library lazily: OSMesa without libOSMesa fails at the first context
        def __init__(self, width, height):
            raise RuntimeError("Attempt to call an undefined function OSMesaCreateContextExt")

    monkeypatch.setattr(render, "gl_context_class", lambda: ("osmesa", Missing))
    with pytest.raises(RenderBackendError, match="osmesa backend cannot make an OpenGL context.*libosmesa6"):
        OffscreenRenderer(scene.compile_scene(), 64, 48)
    out = tmp_path / "game.gif"
    assert replay.main(["--player", "still", "--opponent", "random", "--out", str(out), "--max-steps", "5"]) == 2
    assert "error: the osmesa backend cannot make an OpenGL context" in capsys.readouterr().err and not out.exists()
