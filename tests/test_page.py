"""The page in a real headless Chromium (Playwright), on the model shipped with the
package behind a real local Ray Serve: the part in 3D, its dimensions edited in the form
and the edited STEP read back, a value that breaks the solid, a batch as cards, and no
request leaving the machine."""
import io
import json
import os
import shutil
from pathlib import Path
from urllib.parse import urlparse

import numpy as np
import pytest
import requests
import trimesh
from PIL import Image

from img2cadseq.cad import kernel
from img2cadseq.geometry.framing import foreground_mask, mask_bounds
from img2cadseq.pipeline.compile_check import render_shape
from img2cadseq.ray_session import free_port
from img2cadseq.synth import families

pytestmark = pytest.mark.slow

# A generated part with holes, seen as a scan (STL, mm): the shipped model reconstructs it
# with a hole whose radius the form edits for some of the seeds (deterministic for each;
# which ones depends on the model and the sampler's draws, so the first of HOLE_SEEDS
# that gives a hole is used).
HOLED_PART = ("flange", 0)
SCAN_OPTIONS = {"candidates": "4", "steps": "10"}
HOLE_SEEDS = tuple(range(8))
BACKGROUND = (244, 245, 247)  # viewer.js


@pytest.fixture(scope="module")
def page_url(ray_local, tmp_path_factory):
    from ray import serve

    from serve.app import build_app
    from serve.settings import read_config
    args = read_config()[1]["args"]
    args = {**args, "run": "",
            "results": {"dir": str(tmp_path_factory.mktemp("results")), "max_age_s": 3600, "max_bytes": 10 ** 9},
            "limits": {**args["limits"], "max_inflight": 48}}
    port = free_port(18000, 18999)
    serve.start(http_options={"host": "127.0.0.1", "port": port})
    serve.run(build_app(args), name="img2cadseq-page", route_prefix="/")
    yield f"http://127.0.0.1:{port}"
    serve.shutdown()


@pytest.fixture(scope="module")
def browser():
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("Debian's chromium is not installed (.ci/run installs it)")
    from playwright.sync_api import sync_playwright
    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=chromium, headless=True, args=[
            "--no-sandbox", "--disable-background-networking", "--disable-component-update", "--disable-sync",
            "--no-first-run"])
        yield b
        b.close()


@pytest.fixture()
def page(browser, page_url):
    """A page of the server that fails the test on any request to another host."""
    pg = browser.new_page(viewport={"width": 1280, "height": 1000})
    outside, errors = [], []
    own = urlparse(page_url).netloc

    def route(r):
        if urlparse(r.request.url).netloc == own or r.request.url.startswith(("data:", "blob:")):
            r.continue_()
        else:
            outside.append(r.request.url)
            r.abort()

    pg.route("**/*", route)
    pg.on("pageerror", lambda e: errors.append(str(e)))
    pg.goto(page_url + "/")
    yield pg
    pg.close()
    assert not outside, f"requests left the machine: {outside[:3]}"
    assert not errors, f"the page raised: {errors[:3]}"


def _part(family: str, seed: int):
    """A generated part the shipped model never saw (it trained on the batch of seed 0)."""
    return families.generate_program(family, np.random.default_rng(10_000 + seed), f"{family}_{seed}")


def _render_png(program, path: Path) -> None:
    Image.fromarray(render_shape(kernel.compile_program(program), 256)).save(path)


def _scan_stl(program, path: Path) -> None:
    """The part as a scan would give it: its surface as an STL in mm."""
    tess = kernel.tessellate(kernel.compile_program(program), linear=1e-4, angular=0.2)
    trimesh.Trimesh(tess.vertices * kernel.METRES_TO_MM, tess.triangles, process=False).export(path)


def _canvas(pg) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(pg.locator("canvas.view3d").first.screenshot())).convert("RGB"), float)


def _wait_done(pg, n=1, timeout=180_000):
    pg.wait_for_function(f"document.querySelectorAll('.result[data-state=done], .result[data-state=error]').length"
                         f" >= {n}", timeout=timeout)


def _wait_drawn(pg):
    pg.wait_for_function("document.querySelector('canvas.view3d')?.dataset.loaded", timeout=60_000)


def test_the_part_is_drawn_in_3d_and_turns_with_the_mouse(page, tmp_path):
    render = tmp_path / "part.png"
    _render_png(_part(*HOLED_PART), render)
    page.fill("#candidates", "4")
    page.set_input_files("#files", str(render))
    page.click("#submit")
    _wait_done(page)
    _wait_drawn(page)
    before = _canvas(page)
    drawn = np.any(np.abs(before - BACKGROUND) > 12, axis=2).mean()
    assert drawn > 0.02, f"only {drawn:.1%} of the view differs from the background"
    box = page.locator("canvas.view3d").first.bounding_box()
    x, y = box["x"] + box["width"] / 2, box["y"] + box["height"] / 2
    page.mouse.move(x, y)
    page.mouse.down()
    page.mouse.move(x + 120, y + 40, steps=8)
    page.mouse.up()
    after = _canvas(page)
    assert np.abs(after - before).mean() > 1.0, "a drag did not turn the part"
    # the input image is shown over the view, and a click on another candidate shows that one
    assert page.locator(".stage img.inset").count() == 1
    # the best candidate's outline at the camera found is drawn over the input, on the part
    outline = page.evaluate("""() => { const p = document.querySelector('.input svg.outline path');
        const b = p.getBBox(); return {d: p.getAttribute('d').length, box: [b.x, b.y, b.x + b.width, b.y + b.height]}; }""")
    assert outline["d"] > 100
    mask, why = foreground_mask(np.asarray(Image.open(render).convert("RGB")))
    assert why is None
    part = mask_bounds(mask)
    inter = [max(outline["box"][0], part[0]), max(outline["box"][1], part[1]),
             min(outline["box"][2], part[2]), min(outline["box"][3], part[3])]
    area = lambda b: max(0.0, b[2] - b[0]) * max(0.0, b[3] - b[1])  # noqa: E731
    assert area(inter) / (area(outline["box"]) + area(part) - area(inter)) > 0.6, (outline["box"], part)
    assert "IoU" in page.locator(".input .matched").first.inner_text()
    first = page.locator("canvas.view3d").first.get_attribute("data-loaded")
    others = page.locator(".cand.clickable:not(.best)")
    if others.count():
        others.first.click()
        page.wait_for_function(f"document.querySelector('canvas.view3d').dataset.loaded !== {json.dumps(first)}")
        assert page.locator("canvas.view3d").first.get_attribute("data-loaded").endswith(".glb")


def _upload_holed_scan(pg, tmp_path, seeds=None) -> int:
    """Upload the holed part's scan with the first of `seeds` (default HOLE_SEEDS) whose
    reconstruction has a hole radius in the form; returns that seed."""
    seeds = HOLE_SEEDS if seeds is None else seeds
    scan = tmp_path / "part.stl"
    _scan_stl(_part(*HOLED_PART), scan)
    for name, value in SCAN_OPTIONS.items():
        pg.fill(f"#{name}", value)
    for seed in seeds:
        pg.fill("#seed", str(seed))
        pg.set_input_files("#files", str(scan))
        pg.click("#submit")
        _wait_done(pg)
        _wait_drawn(pg)
        holes = pg.locator("form.variables input[data-kind=radius]")
        if any("hole" in (holes.nth(i).get_attribute("data-where") or "") for i in range(holes.count())):
            return seed
    pytest.fail(f"no seed of {list(seeds)} reconstructs {HOLED_PART} with a hole radius to edit")


def _hole_field(pg, radii=None, tol=1e-6):
    """The form's first hole radius (one the solid has a cylinder of, given its radii)."""
    fields = pg.locator("form.variables input[data-kind=radius]")
    for i in range(fields.count()):
        f = fields.nth(i)
        if "hole" in (f.get_attribute("data-where") or "") and (
                radii is None or any(abs(r - float(f.get_attribute("data-value"))) <= tol for r in radii)):
            return f
    pytest.fail("the reconstruction has no hole radius to edit: "
                + "; ".join(f"{fields.nth(i).get_attribute('name')} {fields.nth(i).input_value()} "
                            f"{fields.nth(i).get_attribute('data-where')}" for i in range(fields.count()))
                + f"; the solid's radii {radii}")


def _check_designer_numbers(pg, page_url):
    """The form shows each dimension as the variables API writes it for a designer (on the
    0.1 mm or 1/64 in grid at its precision, else 4 significant digits), never float noise."""
    rid = pg.locator(".result a.step").first.get_attribute("href").split("/")[3]
    api = requests.get(f"{page_url}/v1/results/{rid}/variables", timeout=30).json()["variables"]
    fields = pg.locator("form.variables input")
    shown = {fields.nth(i).get_attribute("name"): fields.nth(i).input_value() for i in range(fields.count())}
    assert api and shown == {v["name"]: v["text"] for v in api}
    for v in api:
        decimals = len(v["text"].partition(".")[2])
        assert decimals <= 6 and float(v["text"]) == pytest.approx(v["value"], rel=1e-3), v  # 1/64 in: 6


def test_editing_a_hole_radius_in_the_form_gives_a_step_with_that_hole(page, page_url, tmp_path):
    _upload_holed_scan(page, tmp_path)
    with page.expect_download() as original:
        page.click(".result a.step")
    original.value.save_as(tmp_path / "original.step")
    a = kernel.read_step(tmp_path / "original.step")
    ia = kernel.solid_info(a)
    size = max(hi - lo for lo, hi in zip(*ia.bbox))
    field = _hole_field(page, kernel.cylinder_radii(a), 1e-6 * size)
    _check_designer_numbers(page, page_url)
    old = float(field.get_attribute("data-value"))
    new = round(old * 0.8, 3)
    field.fill(str(new))
    loaded = page.locator("canvas.view3d").first.get_attribute("data-loaded")
    page.click("form.variables button")
    page.wait_for_selector(".result .edited a.step", timeout=60_000)
    assert page.locator("canvas.view3d").first.get_attribute("data-loaded") != loaded
    with page.expect_download() as edited:
        page.click(".result .edited a.step")
    edited.value.save_as(tmp_path / "edited.step")
    b = kernel.read_step(tmp_path / "edited.step")
    ib = kernel.solid_info(b)
    assert ib.valid
    ra, rb = kernel.cylinder_radii(a), kernel.cylinder_radii(b)
    tol = 1e-6 * size
    moved = [r for r in ra if abs(r - old) <= tol]
    assert moved and len(ra) == len(rb), (ra, rb, old)
    # every cylinder of the old radius now has the new one, and every other cylinder is as it was
    assert len([r for r in rb if abs(r - new) <= tol]) == len(moved) + len([r for r in ra if abs(r - new) <= tol])
    assert sorted(r for r in ra if abs(r - old) > tol) == pytest.approx(
        sorted(r for r in rb if abs(r - new) > tol), abs=tol)
    assert np.ravel(ib.bbox) == pytest.approx(np.ravel(ia.bbox), abs=tol)  # a hole: the outside is unchanged
    assert ib.volume > ia.volume  # a smaller hole
    if os.environ.get("IMG2CADSEQ_PAGE_SCREENSHOT"):  # docs/serve-3d.png is made so
        page.screenshot(path=os.environ["IMG2CADSEQ_PAGE_SCREENSHOT"], full_page=True)
    # the edited part's variables answer over HTTP too, and its parent is untouched
    rid = page.locator(".result .edited a.step").get_attribute("href").split("/")[3]
    got = requests.get(f"{page_url}/v1/results/{rid}/variables", timeout=30).json()["variables"]
    assert any(v["value"] == pytest.approx(new) for v in got if v["kind"] == "radius")
    assert (tmp_path / "original.step").read_bytes()[:200] == requests.get(
        page_url + page.locator(".result a.step").first.get_attribute("href"), timeout=30).content[:200]


def test_a_value_that_breaks_the_solid_shows_the_error_and_keeps_the_part(page, tmp_path):
    # a hole of 5000 mm in a part of about 150: whether that crosses the part's other loops
    # (invalid) or swallows them (a valid disc) depends on the reconstruction, so the seeds
    # are tried in turn until one breaks; a valid rebuild shows an edited card instead
    start = 0
    while start < len(HOLE_SEEDS):
        seed = _upload_holed_scan(page, tmp_path, HOLE_SEEDS[start:])
        field = _hole_field(page)
        name = field.get_attribute("name")
        loaded = page.locator("canvas.view3d").first.get_attribute("data-loaded")
        before = _canvas(page)
        field.fill("5000")
        page.click("form.variables button")
        page.wait_for_function("document.querySelector('.edit-error').textContent.includes('valid solid') || "
                               "document.querySelector('.result .edited a.step') !== null", timeout=60_000)
        if page.locator(".edited").count() == 0:
            break
        start = HOLE_SEEDS.index(seed) + 1
    else:
        pytest.fail(f"a 5000 mm hole rebuilt a valid part for every seed of {list(HOLE_SEEDS)}")
    message = page.locator(".edit-error").text_content()
    assert message.startswith(f"{name} = 5000: the part is not a valid solid (") and "\n" not in message
    assert page.locator("canvas.view3d").first.get_attribute("data-loaded") == loaded
    assert np.abs(_canvas(page) - before).mean() < 0.5 and page.locator(".edited").count() == 0


def test_a_batch_is_one_card_per_file_each_with_its_state(page, tmp_path):
    names = []
    for i, family in enumerate(("flange", "l_bracket", "plate_holes")):
        path = tmp_path / f"{i}-{family}.png"
        _render_png(_part(family, 0), path)
        names.append(path)
    (tmp_path / "notes.txt").write_text("not a part\n")
    names.append(tmp_path / "notes.txt")
    page.fill("#candidates", "2")
    page.set_input_files("#files", [str(p) for p in names])
    page.click("#submit")
    # every card is there at once, before any result
    assert page.locator(".result").count() == 4
    states = page.eval_on_selector_all(".result", "els => els.map(e => e.dataset.state)")
    assert set(states) <= {"queued", "running"} and "queued" in states
    _wait_done(page, 4)
    states = {p.name: page.locator(f'.result[data-filename="{p.name}"]').get_attribute("data-state") for p in names}
    assert states == {**{p.name: "done" for p in names[:3]}, "notes.txt": "error"}
    assert "not a readable point file" in page.locator('.result[data-filename="notes.txt"] .message').text_content()
    assert page.locator("#status").text_content().startswith("4 done in")
