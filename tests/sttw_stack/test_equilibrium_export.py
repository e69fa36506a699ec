"""sttw_stack.equilibrium.export: the CasADi-generated C of ADESA (and NDESA's residual),
compiled here with gcc and held equal to the numpy solver and the drift model."""

import re
import shutil
import subprocess

import numpy as np
import pytest

from sttw_stack.core.params import VehicleParams
from sttw_stack.equilibrium import adesa, ndesa
from sttw_stack.equilibrium.export import ADESA_OUTPUTS, ADESA_PASSES, GeneratedFunction, write_c
from sttw_stack.model import DriftModel
from sttw_stack.model.drift import param_vector

pytestmark = pytest.mark.skipif(shutil.which("cc") is None, reason="needs a C compiler (cc)")

PARAMS = [
    VehicleParams(),
    VehicleParams(
        mass_kg=3.2, com_height_m=0.15, wheelbase_m=0.33, wheel_radius_m=0.08, front_gyro_factor=1.0
    ),
]


@pytest.fixture(scope="module")
def library(tmp_path_factory):
    """The generated C (with NDESA's residual) compiled as a robot's build would: cc, libm only."""
    folder = tmp_path_factory.mktemp("codegen")
    write_c(folder, with_ndesa_residual=True)
    lib = folder / "libsttw_adesa.so"
    subprocess.run(
        [
            "cc",
            "-std=c99",
            "-Wall",
            "-Werror",
            "-O2",
            "-shared",
            "-fPIC",
            str(folder / "sttw_adesa.c"),
            "-o",
            str(lib),
            "-lm",
        ],
        check=True,
        capture_output=True,
    )
    return folder, lib


def _c_adesa(
    fn: GeneratedFunction, steer: float, yaw: float, p: np.ndarray, tol: float = 1e-12
) -> np.ndarray:
    out = np.empty(len(ADESA_OUTPUTS))
    fn([np.array([steer, yaw]), p, np.array([tol])], [out])
    return out


def test_generated_c_needs_only_libm(library):
    folder, _ = library
    for name in ("sttw_adesa.c", "sttw_adesa.h"):
        includes = set(re.findall(r"#include\s*<([^>]+)>", (folder / name).read_text()))
        assert includes <= {"math.h"}, includes
    readme = (folder / "README.txt").read_text()
    assert "friction_coefficient" in readme and "sttw_ndesa_residual" in readme


@pytest.mark.parametrize("params", PARAMS, ids=["table1", "small"])
@pytest.mark.parametrize("mu", [0.3, 0.5])
def test_generated_adesa_equals_numpy_over_the_papers_range(library, params, mu):
    _, lib = library
    fn = GeneratedFunction(lib, "sttw_adesa")
    yaw, steer_deg = np.meshgrid(np.linspace(0.6, 1.5, 10), np.linspace(5.0, 15.0, 11))
    steer = -np.radians(steer_deg)
    expected = adesa(steer, yaw, params, mu=mu, max_iter=ADESA_PASSES)
    p = param_vector(params, mu)
    got = np.array([_c_adesa(fn, s, w, p) for s, w in zip(steer.ravel(), yaw.ravel())])
    for i, name in enumerate(ADESA_OUTPUTS):
        want = np.asarray(getattr(expected, name), dtype=float).ravel()
        if name == "residual":  # |delta - target| near 1e-13: compare absolutely
            np.testing.assert_allclose(got[:, i], want, rtol=0, atol=1e-12)
        else:
            np.testing.assert_allclose(got[:, i], want, rtol=1e-9, atol=1e-12, err_msg=name)
    assert np.all(got[:, ADESA_OUTPUTS.index("converged")] == 1.0)


def test_generated_adesa_mirrors_left_turns_and_refuses_what_adesa_refuses(library):
    _, lib = library
    fn, p = GeneratedFunction(lib, "sttw_adesa"), param_vector()
    right, left = _c_adesa(fn, -0.2, 1.2, p), _c_adesa(fn, 0.2, -1.2, p)
    np.testing.assert_allclose(left[[0, 1, 2, 5]], -right[[0, 1, 2, 5]], rtol=1e-12)
    np.testing.assert_allclose(left[[3, 4]], right[[3, 4]], rtol=1e-12)
    for steer, yaw in ((np.nan, 1.0), (np.pi / 2, 1.0), (0.1, 0.0), (-0.17, 6.0)):  # the last: no drift
        out = _c_adesa(fn, steer, yaw, p)
        assert out[ADESA_OUTPUTS.index("converged")] == 0.0 and np.isnan(out[ADESA_OUTPUTS.index("roll_rad")])


def test_generated_ndesa_residual_is_the_models_accelerations_and_jacobian(library):
    _, lib = library
    fn = GeneratedFunction(lib, "sttw_ndesa_residual")
    params = PARAMS[1]
    p, model = param_vector(params), DriftModel(params)

    def residual(target, z):
        acc, jac = np.empty(3), np.empty((3, 3))
        fn([np.asarray(target, float), np.asarray(z, float), p], [acc, jac])
        return acc, jac.T  # CasADi is column-major

    eq = ndesa(-0.2, 1.2, params)
    acc, _ = residual([-0.2, 1.2], [eq.roll_rad, eq.front_wheel_rad_s, eq.rear_wheel_rad_s])
    assert np.max(np.abs(acc)) < 1e-9  # NDESA's root is a root of the generated residual
    z = np.array([eq.roll_rad + 0.05, eq.front_wheel_rad_s * 1.1, eq.rear_wheel_rad_s * 0.9])

    def model_acc(zz):
        return model.accelerations([-0.2, zz[0], 0.0, 1.2, zz[1]], [0.0, zz[2]])

    acc, jac = residual([-0.2, 1.2], z)
    np.testing.assert_allclose(acc, model_acc(z), rtol=1e-9, atol=1e-9)
    h = 1e-6
    numeric = np.column_stack([(model_acc(z + h * e) - model_acc(z - h * e)) / (2 * h) for e in np.eye(3)])
    np.testing.assert_allclose(jac, numeric, rtol=1e-5, atol=1e-6)


def test_write_c_refuses_a_file_and_leaves_it_alone(tmp_path):
    target = tmp_path / "not_a_folder"
    target.write_text("keep")
    with pytest.raises(NotADirectoryError):
        write_c(target)
    assert target.read_text() == "keep"
