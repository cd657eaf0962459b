"""Modal analysis of the four states against parameters.md section 7b."""

import json
import subprocess
import sys

import numpy as np
import pytest

import dctjax


@pytest.mark.parametrize("state, dof, rigid", [(1, 13, 2), (2, 12, 1), (3, 13, 2), (4, 12, 1)])
def test_dof_and_rigid_modes(params, state, dof, rigid):
    freq, shapes = dctjax.natural_frequencies(params, state)
    assert freq.shape == (dof,) and shapes.shape == (14, dof)
    assert int(np.sum(np.asarray(freq) == 0.0)) == rigid
    # Mass-normalised shapes: Phi^T M Phi = I.
    inertia = np.asarray(dctjax.dct_network(params.driveline).inertia)
    gram = np.asarray(shapes).T @ (inertia[:, None] * np.asarray(shapes))
    np.testing.assert_allclose(gram, np.eye(dof), atol=1e-9)


def test_shuffle_modes(params):
    f1 = np.asarray(dctjax.natural_frequencies(params, 1)[0])
    f4 = np.asarray(dctjax.natural_frequencies(params, 4)[0])
    shuffle1 = f1[(f1 > 4) & (f1 < 10)]
    shuffle4 = f4[(f4 > 4) & (f4 < 10)]
    assert shuffle1.size == 1 and abs(shuffle1[0] / 6.1 - 1) < 0.03
    assert shuffle4.size == 1 and abs(shuffle4[0] / 7.4 - 1) < 0.03
    # The 2.31 Hz anti-phase mode of the half vehicles (parameters.md 7b).
    assert np.min(np.abs(f1 - 2.31)) < 0.02


def test_modes_satisfy_the_eigenproblem(params):
    net = dctjax.dct_network(params.driveline)
    from dctjax.hybrid import stiffness_matrix

    K = np.asarray(stiffness_matrix(net))
    M = np.diag(np.asarray(net.inertia))
    freq, shapes = (np.asarray(x) for x in dctjax.natural_frequencies(params, 4))
    W = np.asarray(net.coupling_weights)[[1, 2]]  # CL2 and S2 locked
    for f, phi in zip(freq, shapes.T, strict=True):
        np.testing.assert_allclose(W @ phi, 0.0, atol=1e-12)
        r = K @ phi - (2 * np.pi * f) ** 2 * M @ phi
        # Residual lies in the span of the constraint forces W^T lam.
        lam, *_ = np.linalg.lstsq(W.T, r, rcond=None)
        np.testing.assert_allclose(r - W.T @ lam, 0.0, atol=1e-6 * max(1.0, np.abs(K @ phi).max()))


def test_bad_state():
    with pytest.raises(ValueError, match="state"):
        dctjax.natural_frequencies(dctjax.Params(), 5)


def test_cli_modes_json_and_table(capsys):
    # In-process: a subprocess would import JAX and compile the modal analysis again.
    from dctjax._cli import main

    assert main(["modes", "--state", "4", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["state"] == 4 and data["dof"] == 12 and len(data["frequencies_hz"]) == 12
    assert main(["modes", "--state", "1"]) == 0
    table = capsys.readouterr().out
    assert "13 degrees of freedom" in table and "rigid body" in table


# A new Python process imports JAX and the package (~15 s on the 2-core machine); the default set
# runs the same entry point once, from another folder (tests/test_optimise.py,
# test_cli_help_from_another_folder).
@pytest.mark.slow
def test_module_entry_point_runs():
    """`python -m dctjax._cli` works as a program (the console script calls the same `main`)."""
    out = subprocess.run(
        [sys.executable, "-m", "dctjax._cli", "--help"], capture_output=True, text=True, check=True
    ).stdout
    assert "modes" in out and "simulate" in out
