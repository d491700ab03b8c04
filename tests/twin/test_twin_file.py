from __future__ import annotations

import json
import zipfile

import numpy as np
import pytest

from cellrt.errors import BadInput
from cellrt.twin import twinfile


def _arrays(path):
    with np.load(path, allow_pickle=False) as z:
        return {k: z[k] for k in z.files}


def _rewrite(path, arrays):
    with open(path, "wb") as f:
        np.savez(f, **arrays)


def test_roundtrip(twin_path, tiny_run) -> None:
    _, run = tiny_run
    twin = twinfile.load(twin_path)
    np.testing.assert_array_equal(twin.A, run.saved.twin.A)
    np.testing.assert_array_equal(twin.B, run.saved.twin.B)
    x = np.linspace(0, 20, 8)
    np.testing.assert_array_equal(twin.lift(x), run.saved.twin.lift(x))
    h = twin.header
    assert h["format"] == "cellrt-twin" and h["version"] == twinfile.VERSION
    assert h["data_hash"] == run.header["data_hash"]
    assert h["config"]["n_obs"] == 32
    assert len(h["content_sha256"]) == 64 and h["content_sha256"] == twinfile.file_hash(twin_path)
    assert twin.d_z == 36 and twin.A.shape == (36, 36) and twin.B.shape == (36, 5)
    assert twin.spectral_radius < 1.0
    np.testing.assert_array_equal(twin.u_scale, np.ones(5))
    _, extras = twinfile.load_with_extras(twin_path)
    assert extras["dmdc_A"].shape == (4, 4)


def test_tampered_array_is_refused(twin_path, tmp_path) -> None:
    arrays = _arrays(twin_path)
    arrays["B"] = arrays["B"].copy()
    arrays["B"][0, 0] += 1e-9
    bad = tmp_path / "bad.twin.npz"
    _rewrite(bad, arrays)
    with pytest.raises(BadInput, match="content hash mismatch") as e:
        twinfile.load(bad)
    assert str(bad) in str(e.value)


def test_tampered_header_is_refused(twin_path, tmp_path) -> None:
    arrays = _arrays(twin_path)
    head = json.loads(arrays["__header__"].tobytes())
    head["metrics"]["val_one_step_mae_mm"] = 0.0
    arrays["__header__"] = np.frombuffer(json.dumps(head).encode(), dtype=np.uint8)
    bad = tmp_path / "bad.twin.npz"
    _rewrite(bad, arrays)
    with pytest.raises(BadInput, match="content hash mismatch"):
        twinfile.load(bad)


def _resigned(arrays, mutate_header=None):
    """A consistently re-hashed file: tests the checks behind the hash."""
    head = json.loads(arrays["__header__"].tobytes())
    if mutate_header:
        mutate_header(head)
    hb = json.dumps(head).encode()
    body = {k: v for k, v in arrays.items() if not k.startswith("__")}
    out = dict(body)
    out["__header__"] = np.frombuffer(hb, dtype=np.uint8)
    out["__sha256__"] = np.frombuffer(twinfile.content_hash(hb, body).encode(), dtype=np.uint8)
    return out


def test_wrong_version_is_refused(twin_path, tmp_path) -> None:
    bad = tmp_path / "v2.twin.npz"
    _rewrite(bad, _resigned(_arrays(twin_path), lambda h: h.update(version=2)))
    with pytest.raises(BadInput, match="version 2 is not supported"):
        twinfile.load(bad)


def test_wrong_shape_is_refused(twin_path, tmp_path) -> None:
    arrays = _arrays(twin_path)
    arrays["A"] = arrays["A"][:-1, :-1]
    bad = tmp_path / "shape.twin.npz"
    _rewrite(bad, _resigned(arrays))
    with pytest.raises(BadInput, match="'A' has shape"):
        twinfile.load(bad)


def test_not_a_twin(tmp_path, twin_path) -> None:
    text = tmp_path / "x.twin.npz"
    text.write_text("hello")
    with pytest.raises(BadInput, match="not a twin file"):
        twinfile.load(text)
    with pytest.raises(BadInput, match="no such twin file"):
        twinfile.load(tmp_path / "missing.twin.npz")
    pickled = tmp_path / "obj.npz"
    np.savez(pickled, A=np.array([{"a": 1}], dtype=object))
    with pytest.raises(BadInput):
        twinfile.load(pickled)
    plain = tmp_path / "plain.npz"
    twinfile.export_plain(twinfile.load(twin_path), plain)
    with pytest.raises(BadInput, match="plain export"):
        twinfile.load(plain)


def test_truncated_file_is_refused(twin_path, tmp_path) -> None:
    cut = tmp_path / "cut.twin.npz"
    cut.write_bytes(twin_path.read_bytes()[:-5000])
    with pytest.raises(BadInput):
        twinfile.load(cut)


def test_plain_export_loads_without_pickle(twin_path, tmp_path) -> None:
    out = tmp_path / "plain.npz"
    twin, extras = twinfile.load_with_extras(twin_path)
    twinfile.export_plain(twin, out, extras)
    with np.load(out, allow_pickle=False) as z:
        for k in ("A", "B", "pca_modes", "pca_mean", "cheb_basis", "enc_w0", "dec_skip", "dmdc_A"):
            assert k in z.files
        np.testing.assert_array_equal(z["A"], twin.A)
        header = json.loads(str(z["header_json"]))
    assert header["data_hash"] == twin.header["data_hash"]
    assert zipfile.is_zipfile(out)
