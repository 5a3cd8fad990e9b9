"""``fmapflow view``: the page of a finished run, checked in a real headless Chromium.

Every viewer is drawn (WebGL through the one three.js renderer: pixels of the shape in each
viewer's rectangle), a real mouse click on one shape snaps to its nearest pickable vertex
and puts a marker on every other viewer at that vertex's image through the network (the
same vertex as ``StoredNetwork.transfer``, drawn there on the screen), the co-segmentation
colouring follows the ``.seg`` files, and the page loads nothing from the network.  The
browser tests are skipped when no Chromium can be found or started (``.ci/run`` installs
Debian's).  A screenshot is kept in ``benchmarks/results/view_screenshot.png``
(``FMAPFLOW_SCREENSHOT=1`` refreshes it).
"""

from __future__ import annotations

import base64
import io
import json
import os
import shutil
import threading
import urllib.request
from pathlib import Path

import numpy as np
import pytest
import trimesh

import fmapflow
from fmapflow.apps import render as R
from fmapflow.apps import view as V
from fmapflow.apps.coseg_io import write_cosegmentation
from fmapflow.cli import main
from fmapflow.evaluation.datasets import read_seg
from fmapflow.geometry.mesh import read_trimesh

# the picture kept in the repository is refreshed only on request (a test run must not
# modify the checkout): FMAPFLOW_SCREENSHOT=1 pytest tests/test_view.py
KEPT_SCREENSHOT = Path(__file__).resolve().parents[1] / "benchmarks" / "results" / \
    "view_screenshot.png"
BROWSERS = ("chromium", "chromium-browser", "google-chrome", "google-chrome-stable")
MARK = (255, 0, 255)
BACKGROUND = (0xF4, 0xF5, 0xF7)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(store path, StoredNetwork, coseg folder) of a finished 4-chair run."""
    from fmapflow.synth.collection import write_collection
    from fmapflow.workflow.run import connect, run_collection

    d = tmp_path_factory.mktemp("view")
    write_collection(d, family="chairs", count=4, seed=0)
    store = d / "run.zarr"
    with connect(workers=1, dashboard=None) as client:
        run_collection(d / "shapes", store, client=client,
                       config=fmapflow.Config(levels=1, samples=20, basis_size=10))
    write_cosegmentation(store, out=d / "coseg", plot=False)
    return store, fmapflow.open_store(store), d / "coseg"


@pytest.fixture(scope="module")
def browser():
    """A headless system Chromium driven by Playwright (skip when there is none)."""
    exe = next((p for p in map(shutil.which, BROWSERS) if p), None)
    if exe is None:
        pytest.skip("no chromium found (apt-get install chromium; .ci/run does): "
                    "the browser tests of fmapflow view are skipped")
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright is not installed (pip install playwright)")
    pw = sync_api.sync_playwright().start()
    try:
        b = pw.chromium.launch(executable_path=exe, args=["--no-sandbox"])
    except Exception as exc:  # noqa: BLE001 -- any launch failure means: no usable browser
        pw.stop()
        pytest.skip(f"{exe} could not be started headless ({str(exc).splitlines()[0]}): "
                    "the browser tests of fmapflow view are skipped")
    yield b
    b.close()
    pw.stop()


def _open(browser, page_path: Path):
    """A page on ``page_path`` (file://), drawn once; with its errors and remote requests."""
    page = browser.new_page(viewport={"width": 1300, "height": 860}, device_scale_factor=1)
    errors, remote = [], []
    page.on("pageerror", lambda e: errors.append(str(e)))
    page.on("request", lambda r: None if r.url.startswith(("file:", "data:", "blob:"))
            else remote.append(r.url))
    page.goto(page_path.resolve().as_uri())
    page.wait_for_function("window.fmapflowView && window.fmapflowView.frames() > 0",
                           timeout=20_000)
    return page, errors, remote


def _image(page) -> np.ndarray:
    from PIL import Image

    return np.asarray(Image.open(io.BytesIO(page.screenshot())).convert("RGB")).astype(int)


def _rects(page) -> list[dict]:
    return page.evaluate("""fmapflowView.viewers.map(v => {
        const r = v.view.getBoundingClientRect();
        return {id: v.id, left: r.left, top: r.top, width: r.width, height: r.height,
                frames: v.frames};})""")


def _shape_pixels(img: np.ndarray, r: dict) -> np.ndarray:
    x0, y0 = int(r["left"]) + 2, int(r["top"]) + 2
    box = img[y0: y0 + int(r["height"]) - 4, x0: x0 + int(r["width"]) - 4].reshape(-1, 3)
    return box[np.abs(box - BACKGROUND).sum(axis=1) > 12]


def _assert_every_viewer_drawn(page, ids) -> np.ndarray:
    rects = _rects(page)
    assert [r["id"] for r in rects] == list(ids)
    img = _image(page)
    for r in rects:
        assert r["frames"] >= 1, f"viewer {r['id']} was never drawn"
        shape = _shape_pixels(img, r)
        area = r["width"] * r["height"]
        assert 0.04 * area < len(shape) < 0.9 * area, \
            f"viewer {r['id']}: {len(shape)} shape pixels of {area}"
        assert len(np.unique(shape // 8, axis=0)) > 20, f"viewer {r['id']}: flat, unshaded"
    return img


def _near(img: np.ndarray, xy, colour, radius: int = 1) -> bool:
    x, y = round(xy[0]), round(xy[1])
    patch = img[y - radius: y + radius + 1, x - radius: x + radius + 1].reshape(-1, 3)
    return bool(np.any(np.abs(patch - np.array(colour)).sum(axis=1) <= 24))


def test_page_renders_and_a_click_marks_the_images(browser, run, tmp_path, capsys):
    store, st, _ = run
    out = tmp_path / "view"
    assert main(["view", "--store", str(store), "--out", str(out), "--pickable", "200"]) == 0
    assert capsys.readouterr().out.strip() == (out / "index.html").resolve().as_uri()
    summary = json.loads((out / "view.json").read_text())
    ids = summary["shown"]
    assert sorted(ids) == sorted(st.ids) and ids[0] == summary["template"] == st.ids[0]
    assert summary["colouring"] == "colour_field"
    page, errors, remote = _open(browser, out / "index.html")
    try:
        # the descriptor layout: one point per shape, hover text = its id
        titles = page.eval_on_selector_all("#scatter circle", "cs => cs.map(c => "
                                           "[c.dataset.id, c.querySelector('title').textContent])")
        assert [t[0] for t in titles] == st.ids
        assert all(t[1].startswith(t[0]) for t in titles)
        before = _assert_every_viewer_drawn(page, ids)

        # a real click on shape 1, on the screen position of one of its pickable vertices
        src = 1
        data = page.evaluate(f"fmapflowView.data.shapes[{src}]")
        pick_xyz = np.array([data["points"][str(v)] for v in data["pick"]])
        picked = None
        for k in range(0, len(data["pick"]), 7):
            xy = page.evaluate(f"fmapflowView.project({src}, {pick_xyz[k].tolist()})")
            page.mouse.click(*xy)
            picked = page.evaluate("fmapflowView.last()")
            if picked is not None:
                break
        assert picked is not None, "no click hit the shape"
        page.wait_for_function("fmapflowView.frames() > 1")
        after = _image(page)
        shot = (KEPT_SCREENSHOT if os.environ.get("FMAPFLOW_SCREENSHOT") == "1"
                else tmp_path / "view_screenshot.png")
        shot.parent.mkdir(parents=True, exist_ok=True)
        page.screenshot(path=str(shot))

        assert picked["source"] == ids[src]
        hit = np.array(picked["hit"])
        k = int(np.argmin(((pick_xyz - hit) ** 2).sum(axis=1)))  # snapped to the nearest
        assert picked["vertex"] == data["pick"][k]
        vertex = picked["vertex"]
        markers = page.evaluate("""fmapflowView.viewers.map(v => ({
            marker: v.box.dataset.marker, visible: v.marker.visible,
            xyz: v.marker.position.toArray()}))""")
        for t, (tid, m) in enumerate(zip(ids, markers, strict=True)):
            expect = vertex if t == src else int(st.transfer(ids[src], tid, [vertex],
                                                             conversion="guided")[0])
            assert m["visible"] and int(m["marker"]) == int(picked["images"][tid]) == expect
            mesh = st.mesh(tid)
            row = int(np.flatnonzero(st.vertex_ids(tid) == expect)[0])
            np.testing.assert_allclose(m["xyz"], mesh.vertices[row], atol=1e-5)
            xy = page.evaluate(f"fmapflowView.project({t}, {m['xyz']})")
            assert _near(after, xy, MARK), f"viewer {tid}: no marker drawn at vertex {expect}"
            x, y = round(xy[0]), round(xy[1])
            assert np.any(after[y - 1: y + 2, x - 1: x + 2] != before[y - 1: y + 2, x - 1: x + 2])
        assert not errors and not remote, (errors, remote)
    finally:
        page.close()


def test_coseg_colouring_follows_the_seg_files(browser, run, tmp_path):
    store, st, cdir = run
    out = tmp_path / "coseg_view"
    doc = V.build_view(store, out, coseg=cdir, max_shapes=3, pickable=50)
    assert doc["colouring"] == "coseg" and len(doc["shown"]) == 3
    cdoc = json.loads((cdir / "coseg.json").read_text())
    page, errors, _ = _open(browser, out / "index.html")
    try:
        _assert_every_viewer_drawn(page, doc["shown"])
        legend = page.eval_on_selector_all(".legend div:last-child", "ds => ds[0].textContent")
        for name in (cdoc.get("part_names") or {}).values():
            assert name in legend
        shapes = page.evaluate("fmapflowView.data.shapes")
        palette = np.round(R.label_palette(cdoc["n_parts"]) * 255)
        for s in shapes:
            sid = s["id"]
            assert s["colour_on"] == "face" and s["shown_faces"] == s["n_faces"]
            lab = read_seg(cdir / f"{sid}.seg",
                           n_faces=len(read_trimesh(st.shape_path(sid)).faces))
            src_faces = st.mesh(sid).source_face_ids
            lab = lab if src_faces is None else lab[src_faces]
            shown = np.frombuffer(base64.b64decode(s["labels"]), dtype=np.int32)
            np.testing.assert_array_equal(shown, lab)
            col = np.frombuffer(base64.b64decode(s["colours"]), dtype=np.uint8).reshape(-1, 3)
            np.testing.assert_array_equal(col[lab >= 0], palette[lab[lab >= 0]])
        assert not errors, errors
    finally:
        page.close()


# -- without a browser ------------------------------------------------------------------------
def test_decimate_keeps_the_budget_and_the_surface():
    m = trimesh.creation.icosphere(subdivisions=6)  # 81920 faces
    Vd, Fd, inv, kept = V.decimate(m.vertices, m.faces, max_faces=5000)
    assert 2000 < len(Fd) <= 5000 and len(inv) == len(m.vertices)
    assert Fd.min() >= 0 and Fd.max() < len(Vd) and kept.max() < len(m.faces)
    assert np.all(Fd[:, 0] != Fd[:, 1]) and np.all(Fd[:, 1] != Fd[:, 2])
    np.testing.assert_allclose(np.linalg.norm(Vd, axis=1), 1.0, atol=0.05)
    small = V.decimate(m.vertices, m.faces, max_faces=10**6)
    assert len(small[1]) == len(m.faces)


def test_layout_and_spread_shapes():
    rng = np.random.default_rng(0)
    D = np.vstack([rng.normal(0, 0.01, (20, 64)), rng.normal(5, 0.01, (3, 64))])
    xy, frac = V.descriptor_layout(D)
    assert xy.shape == (23, 2) and frac[0] > 0.9
    ids = [str(k) for k in range(23)]
    pick = V.spread_shapes(ids, D, 2, first="0")
    assert pick[0] == "0" and int(pick[1]) >= 20  # the far cluster
    assert V.spread_shapes(ids[:3], D[:3], 5, first="2") == ["2", "0", "1"]


def test_serve_answers_on_loopback(run, tmp_path):
    store, _, _ = run
    out = tmp_path / "served"
    V.build_view(store, out, max_shapes=2, pickable=10)
    server = V.make_server(out, port=0)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        url = V.page_url(server)
        assert url.startswith("http://127.0.0.1:")
        with urllib.request.urlopen(url, timeout=10) as r:
            body = r.read()
        assert body == (out / "index.html").read_bytes() and b"fmapflow-data" in body
    finally:
        server.shutdown()
        server.server_close()
        thread.join(5)
