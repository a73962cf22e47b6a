"""Pictures and features are the same bits on every CPU (docs/world.md, "The same pictures
on every CPU").

numpy, OpenCV and OpenBLAS pick vector kernels for the CPU they run on (AVX-512, AVX2, SSE);
a kernel whose last bits depend on that choice changes a picture, its ORB features, the
mission's rewards and every golden. numpy's float32 power did: the goldens flown on AVX-512
machines failed on an AVX2 one, through the ground's mosaic. Two checks guard it:

- the pixel path is flown twice in fresh processes, once as usual and once with numpy's and
  OpenBLAS's vector levels above their baseline, OpenCV's AVX-512 and glibc's FMA variants of
  libm switched off, and must hash the same (numpy and OpenBLAS: AVX-512 or AVX2 against SSE
  kernels, whichever the CPU has; OpenCV: AVX-512 against AVX2 where the CPU has AVX-512,
  else the same kernels twice);
- the modules that compute pixels call no numpy function whose kernels differ by CPU (sin,
  cos, exp, log, power, ...: numpy runs Intel's SVML on AVX-512 CPUs and other code on the
  rest), and raise nothing to a power other than an integer literal, so a machine without
  AVX-512 cannot miss what the first check would only see on one.
"""

from __future__ import annotations

import ast
import json
import os
import platform
import subprocess
import sys
from pathlib import Path

import numpy as np

import dmarl

_FLY_THE_PIXEL_PATH = """
import hashlib, json
from dmarl.config import FACES, preset
from dmarl.world.textures import build_textures
from dmarl.world.viewcache import ViewCache
cfg = preset("tiny")
out = {}
t = build_textures(cfg.scene, cfg.scene_seed)
h = hashlib.sha256()
for key in sorted(t.faces):
    h.update(t.faces[key].image.tobytes())
h.update(t.ground.image.tobytes())
out["textures"] = h.hexdigest()
vc = ViewCache(cfg)
h = hashlib.sha256()
for face in FACES:
    for r in range(cfg.grid.rows):
        for c in range(cfg.grid.cols):
            for v in range(cfg.scene.jitter_variants):
                img = vc.get(face, (r, c), v)[0]
                s = vc.shot(face, (r, c), v)
                h.update(img.tobytes() + s.jpeg + s.keypoints.tobytes() + s.descriptors.tobytes())
out["pictures, JPEG, ORB"] = h.hexdigest()
print(json.dumps(out))
"""


def _numpy_dispatch() -> list[str]:
    """numpy's dispatched vector levels (numpy >= 2 keeps the table in numpy._core; 1.26.0
    only in numpy.core)."""
    import importlib

    for where in ("numpy._core._multiarray_umath", "numpy.core._multiarray_umath"):
        try:
            return list(importlib.import_module(where).__cpu_dispatch__)
        except (ImportError, AttributeError):
            continue
    raise AssertionError("numpy exposes no __cpu_dispatch__")


_SWITCHES = ("NPY_DISABLE_CPU_FEATURES", "OPENCV_CPU_DISABLE", "OPENBLAS_CORETYPE", "GLIBC_TUNABLES")


def _opencv_avx512() -> list[str]:
    import cv2

    # getCPUFeaturesLine: baseline names plain, dispatched ones starred ('?': not on this CPU)
    starred = [w.strip("*?") for w in cv2.getCPUFeaturesLine().split() if w.startswith("*")]
    return [w for w in starred if w.startswith("AVX512")]


def _baseline_env() -> dict[str, str]:
    """Environment that switches off numpy's vector kernels above its baseline (SSE4.2 on
    x86-64), OpenCV's AVX-512 ones, OpenBLAS's AVX ones and glibc's FMA variants of libm
    (``math.sin`` and the like use them where the CPU has FMA).

    OpenCV keeps its AVX2 kernels: built with fused multiply-adds, they round an ORB sample
    position differently from its SSE build once in ten thousand descriptors, so x86 CPUs
    without AVX2 (made before 2013-2015) can give other descriptors (docs/world.md)."""
    env = {"NPY_DISABLE_CPU_FEATURES": " ".join(_numpy_dispatch())}
    if _opencv_avx512():
        env["OPENCV_CPU_DISABLE"] = ",".join(_opencv_avx512())
    if platform.machine() in ("x86_64", "AMD64"):
        env["OPENBLAS_CORETYPE"] = "Nehalem"  # SSE4.2 kernels, runnable on any x86-64-v2
        env["GLIBC_TUNABLES"] = "glibc.cpu.hwcaps=-AVX2,-FMA,-FMA4,-AVX"
    return env


def _usual_env() -> dict[str, str]:
    """This process's environment without any of the switches (set by a user or a CI)."""
    return {k: v for k, v in os.environ.items() if k not in _SWITCHES}


def _hashes(extra: dict[str, str]) -> dict[str, str]:
    env = {**_usual_env(), "DMARL_CACHE": "off", **extra}
    res = subprocess.run(
        [sys.executable, "-c", _FLY_THE_PIXEL_PATH], env=env, capture_output=True, text=True, timeout=600
    )
    assert res.returncode == 0, res.stderr
    out: dict[str, str] = json.loads(res.stdout.strip().splitlines()[-1])
    return out


def test_pictures_and_features_are_the_same_with_the_cpus_vector_kernels_switched_off() -> None:
    usual, baseline = _hashes({}), _hashes(_baseline_env())
    assert usual["textures"] == baseline["textures"], "textures depend on the CPU's vector kernels"
    assert usual["pictures, JPEG, ORB"] == baseline["pictures, JPEG, ORB"], (
        "pictures, JPEG bytes or ORB features depend on the CPU's vector kernels"
    )


def test_the_baseline_environment_really_switches_the_kernels_off() -> None:
    """The check above would pass vacuously if the switches did nothing."""
    code = (
        "import importlib, json, cv2, numpy as np\n"
        "for w in ('numpy._core._multiarray_umath', 'numpy.core._multiarray_umath'):\n"
        "    try:\n"
        "        m = importlib.import_module(w); break\n"
        "    except ImportError:\n"
        "        pass\n"
        "np.ones((64, 64)) @ np.ones((64, 64))\n"
        "on = [k for k in m.__cpu_dispatch__ if m.__cpu_features__.get(k)]\n"
        "print(json.dumps([on, cv2.getCPUFeaturesLine()]))"
    )
    env = {**_usual_env(), **_baseline_env(), "OPENBLAS_VERBOSE": "2"}
    res = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    numpy_on, cv_line = json.loads(res.stdout.strip().splitlines()[-1])
    assert numpy_on == []
    assert all(w.endswith("?") for w in cv_line.split() if w.startswith("*AVX512"))
    if "OPENBLAS_CORETYPE" in env:  # OpenBLAS names the kernels it took
        assert "Core: Nehalem" in res.stdout + res.stderr


# numpy functions whose float kernels are chosen by CPU (SVML on AVX-512, other code elsewhere)
_CPU_SPECIFIC = {
    "sin", "cos", "tan", "arcsin", "arccos", "arctan", "arctan2", "sinh", "cosh", "tanh",
    "arcsinh", "arccosh", "arctanh", "exp", "exp2", "expm1", "log", "log2", "log10", "log1p",
    "power", "float_power", "cbrt", "hypot", "logaddexp", "logaddexp2",
}  # fmt: skip
_PIXEL_PATH = (
    "world/textures.py",
    "world/render.py",
    "world/scene.py",
    "world/viewpoints.py",
    "world/viewcache.py",
    "core/geometry.py",
)


def _offences(source: str) -> list[str]:
    found: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            f = node.func
            if f.attr in _CPU_SPECIFIC and isinstance(f.value, ast.Name) and f.value.id in ("np", "numpy"):
                found.append((node.lineno, f"line {node.lineno}: np.{f.attr}(...)"))
        exponent = None
        if isinstance(node, ast.Call) and isinstance(node.func, ast.Name) and node.func.id == "pow":
            exponent = node.args[1] if len(node.args) > 1 else None
        if isinstance(node, ast.BinOp) and isinstance(node.op, ast.Pow):
            exponent = node.right
        elif isinstance(node, ast.AugAssign) and isinstance(node.op, ast.Pow):
            exponent = node.value
        if exponent is not None and not (isinstance(exponent, ast.Constant) and type(exponent.value) is int):
            line = exponent.lineno
            found.append((line, f"line {line}: ** {ast.unparse(exponent)} (only integer literals)"))
    return [text for _, text in sorted(found)]


def test_the_pixel_path_uses_no_cpu_specific_numpy_kernel() -> None:
    pkg = Path(dmarl.__file__).parent
    bad = {rel: _offences((pkg / rel).read_text()) for rel in _PIXEL_PATH}
    assert {k: v for k, v in bad.items() if v} == {}, "use math.* on scalars, or exactly rounded operations"


def test_the_static_check_finds_what_it_forbids() -> None:
    lines = ["import numpy as np", "a = np.cos(x)", "b = (1.0 + r2) ** 1.5", "c = x ** 2", "c **= k"]
    src = "\n".join([*lines, "d = np.sqrt(x)", "e = pow(x, 0.5)", ""])
    assert _offences(src) == [
        "line 2: np.cos(...)",
        "line 3: ** 1.5 (only integer literals)",
        "line 5: ** k (only integer literals)",
        "line 7: ** 0.5 (only integer literals)",
    ]
    assert np.float32(2.0) ** 2 == 4.0  # an integer literal power is numpy's exact square
