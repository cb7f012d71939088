"""Log.save / Log.load: a round trip, and files that are not logs named as such without unpickling them."""

from __future__ import annotations

import pathlib

import numpy as np
import pytest

from idmpc.closedloop.log import Log


def _log(n=5, nq=3) -> Log:
    z = np.zeros((n, nq))
    return Log(t=np.arange(n) * 1e-3, q=z + 1.0, v=z, u=z, u_applied=z, optimality_error=np.zeros(n),
               update_time=np.full(n, 1e-4), extra={"gmres_residual": np.ones(n)}, meta={"experiment": "swingup"})


class _TouchOnUnpickle:
    """Unpickling this object creates the file ``path``: a witness that something was unpickled."""

    def __init__(self, path):
        self.path = path

    def __reduce__(self):
        return (pathlib.Path.touch, (pathlib.Path(self.path),))


def test_round_trip(tmp_path):
    run = _log()
    back = Log.load(run.save(tmp_path / "run.npz"))
    assert np.array_equal(back.q, run.q) and np.array_equal(back.update_time, run.update_time)
    assert back.meta == {"experiment": "swingup"} and np.array_equal(back.extra["gmres_residual"], np.ones(5))


def test_truncated_file_is_named(tmp_path):
    path = _log().save(tmp_path / "run.npz")
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match=rf"{path} is not a log written by idmpc: not an \.npz \(zip\) archive; "
                                         "truncated, or another kind of file"):
        Log.load(path)


def test_other_file_is_named(tmp_path):
    path = tmp_path / "notes.npz"
    path.write_text("hello")
    with pytest.raises(ValueError, match=f"{path} is not a log written by idmpc: not an .npz"):
        Log.load(path)
    with pytest.raises(FileNotFoundError, match="missing.npz"):
        Log.load(tmp_path / "missing.npz")


def test_pickled_data_is_never_unpickled(tmp_path):
    witness = tmp_path / "unpickled"
    # not a log at all: other arrays, one of Python objects
    other = tmp_path / "other.npz"
    np.savez(other, a=np.array([_TouchOnUnpickle(witness)], dtype=object))
    with pytest.raises(ValueError, match=f"{other} is not a log written by idmpc: it lacks the arrays 't', 'q'.* "
                                         r"\(it has 'a'\)") as e:
        Log.load(other)
    assert "allow_pickle" not in str(e.value) and "unsafe" not in str(e.value)
    # a log's arrays with Python objects in one of them
    run = _log()
    arrays = {k: getattr(run, k) for k in ("t", "q", "v", "u", "u_applied", "optimality_error", "update_time")}
    arrays["extra__x"] = np.array([_TouchOnUnpickle(witness)], dtype=object)
    sneaky = tmp_path / "sneaky.npz"
    np.savez(sneaky, **arrays)
    with pytest.raises(ValueError, match="array 'extra__x' holds Python objects \\(not loaded: that would unpickle "
                                         "it\\)") as e:
        Log.load(sneaky)
    assert "allow_pickle" not in str(e.value) and "unsafe" not in str(e.value)
    assert not witness.exists()
    # the witness works: numpy with allow_pickle=True does unpickle it
    with np.load(sneaky, allow_pickle=True) as z:
        z["extra__x"]
    assert witness.exists()


def test_wrong_shapes_and_metadata_are_named(tmp_path):
    run = _log()
    run.q = run.q[:3]
    with pytest.raises(ValueError, match=r"array 'q' has shape \(3, 3\), expected \(n, dimension\) with n = 5"):
        Log.load(run.save(tmp_path / "short.npz"))
    run = _log()
    arrays = {k: getattr(run, k) for k in ("t", "q", "v", "u", "u_applied", "optimality_error", "update_time")}
    arrays["meta_json"] = np.array("{not json")
    path = tmp_path / "meta.npz"
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="its metadata is not JSON"):
        Log.load(path)
    arrays.pop("meta_json")
    arrays["t"] = np.array(["a"] * 5)
    np.savez(path, **arrays)
    with pytest.raises(ValueError, match="array 't' has dtype <U1, not numbers"):
        Log.load(path)
