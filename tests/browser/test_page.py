"""The web page in headless Chromium against a live `hemirad serve` (run by tests/browser/run.sh).

Each check is what a person does: the settings form shows this server's defaults and limits; the
Cornell box, uploaded through the page's file input, converges with its snapshot on screen, and
both the image view and the 3D view show the red wall left of the green one (and, from the
server's own scene.glb, look alike: same exposure and tone curve); a slow job stops when
its Cancel button is pressed; a broken file shows the server's own reason; the page fits a phone's
width; and the browser's console has no error. Screenshots go to SHOTS (default docs/).
"""

import base64
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tempfile
import time
import traceback
import urllib.error
import urllib.request
import uuid
from pathlib import Path

from PIL import Image, ImageChops, ImageStat
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.common.keys import Keys
from selenium.webdriver.support.ui import WebDriverWait

ROOT = Path(__file__).resolve().parents[2]
HEMIRAD = os.environ.get("HEMIRAD", str(ROOT / "target/release/hemirad"))
SHOTS = Path(os.environ.get("SHOTS", ROOT / "docs"))
CORNELL = ROOT / "scenes/cornell.gltf"
# How long a step may wait before it fails: a bound on hanging, never a performance claim.
PATIENCE = 120
# The server's element cap, which the form must show as the limit.
MAX_ELEMENTS = 60000
# Most a channel of the 3D view may differ from the image view on average (of 255, see
# view_difference): the two draw the same vertex values at different resolutions.
SAME_VIEW = 4.0
# Settings of the quick job and of the slow one (which is only ever cancelled).
QUICK = {"elements": "3000", "hemicube": "64", "width": "256", "height": "256"}
SLOW = {"elements": "16000", "hemicube": "128", "threshold": "0.000001", "width": "128", "height": "128"}


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self):
        self.port = free_port()
        self.base = f"http://127.0.0.1:{self.port}"
        self.log = tempfile.NamedTemporaryFile(prefix="hemirad-browser-server-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(
            [HEMIRAD, "serve", "--listen", f"127.0.0.1:{self.port}", "--workers", "1",
             "--max-elements", str(MAX_ELEMENTS), "--max-solve-time", "5m"],
            stdout=self.log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + PATIENCE
        while time.monotonic() < deadline:
            try:
                with urllib.request.urlopen(f"{self.base}/healthz", timeout=2):
                    return
            except OSError:
                time.sleep(0.1)
        raise RuntimeError(f"the server did not start; its log is {self.log.name}")

    def request(self, path, method="GET", body=None, headers=None):
        req = urllib.request.Request(self.base + path, data=body, method=method, headers=headers or {})
        try:
            with urllib.request.urlopen(req, timeout=PATIENCE) as r:
                return r.status, r.headers, r.read()
        except urllib.error.HTTPError as e:
            return e.code, e.headers, e.read()

    def json(self, path):
        status, _, body = self.request(path)
        assert status == 200, (path, status, body)
        return json.loads(body)

    def stop(self):
        self.proc.terminate()
        try:
            self.proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def multipart(name, filename, data):
    boundary = uuid.uuid4().hex
    body = (f"--{boundary}\r\nContent-Disposition: form-data; name=\"{name}\"; filename=\"{filename}\"\r\n"
            f"Content-Type: application/octet-stream\r\n\r\n").encode() + data + f"\r\n--{boundary}--\r\n".encode()
    return body, f"multipart/form-data; boundary={boundary}"


def stand_in_glb():
    """The Cornell box as a baked file would carry it, made here without hemirad: each surface's
    base colour (an emitter's white) as per-vertex COLOR_0 and unlit white materials (KHR_materials_unlit)."""
    doc = json.loads(CORNELL.read_text())
    uri = doc["buffers"][0]["uri"]
    data = bytearray(base64.b64decode(uri.split(",", 1)[1]))
    for mesh in doc["meshes"]:
        for prim in mesh["primitives"]:
            material = doc["materials"][prim["material"]]
            lit = any(material.get("emissiveFactor", [0, 0, 0]))
            rgb = [1.0, 1.0, 1.0] if lit else material["pbrMetallicRoughness"]["baseColorFactor"][:3]
            count = doc["accessors"][prim["attributes"]["POSITION"]]["count"]
            while len(data) % 4:
                data.append(0)
            doc["bufferViews"].append({"buffer": 0, "byteOffset": len(data), "byteLength": 12 * count})
            data += struct.pack(f"<{3 * count}f", *(rgb * count))
            doc["accessors"].append({"bufferView": len(doc["bufferViews"]) - 1, "componentType": 5126,
                                     "count": count, "type": "VEC3"})
            prim["attributes"]["COLOR_0"] = len(doc["accessors"]) - 1
    for m in doc["materials"]:
        m.setdefault("extensions", {})["KHR_materials_unlit"] = {}
        m.setdefault("pbrMetallicRoughness", {})["baseColorFactor"] = [1.0, 1.0, 1.0, 1.0]
    doc["extensionsUsed"] = sorted(set(doc.get("extensionsUsed", [])) | {"KHR_materials_unlit"})
    while len(data) % 4:
        data.append(0)
    doc["buffers"] = [{"byteLength": len(data)}]
    text = json.dumps(doc).encode()
    text += b" " * (-len(text) % 4)
    total = 12 + 8 + len(text) + 8 + len(data)
    return (struct.pack("<4sII", b"glTF", 2, total) + struct.pack("<I4s", len(text), b"JSON") + text
            + struct.pack("<I4s", len(data), b"BIN\0") + bytes(data))


STAND_IN_SCRIPT = """
(() => {
  const glb = Uint8Array.from(atob('%s'), (c) => c.charCodeAt(0));
  const real = window.fetch.bind(window);
  window.fetch = (input, init) => {
    const url = new URL(typeof input === 'string' ? input : input.url, location.href);
    if (/^\\/v1\\/jobs\\/[^/]+\\/scene\\.glb$/.test(url.pathname)) {
      return Promise.resolve(new Response(glb, { status: 200, headers: { 'content-type': 'model/gltf-binary' } }));
    }
    return real(input, init);
  };
})();
"""


def browser():
    options = webdriver.ChromeOptions()
    options.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    profile = tempfile.mkdtemp(prefix="hemirad-browser-profile-")
    for flag in ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--no-first-run", "--disable-quic",
                 f"--user-data-dir={profile}", "--window-size=1280,1100",
                 # WebGL without a GPU: SwiftShader, which Chromium no longer falls back to on its own.
                 "--enable-unsafe-swiftshader", "--use-angle=swiftshader"]:
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    service = Service(shutil.which("chromedriver") or "/usr/bin/chromedriver")
    return webdriver.Chrome(service=service, options=options), profile


class Page:
    def __init__(self, driver, server):
        self.d = driver
        self.server = server

    def el(self, id_):
        return self.d.find_element(By.ID, id_)

    def wait(self, what, cond, timeout=PATIENCE):
        try:
            return WebDriverWait(self.d, timeout, poll_frequency=0.05).until(lambda _: cond())
        except Exception as e:
            raise AssertionError(f"waited {timeout} s for {what}") from e

    def text(self, id_):
        return self.el(id_).text.strip()

    def set_settings(self, values):
        self.d.execute_script("document.getElementById('settings').open = true")
        self.el("reset-settings").click()
        for name, value in values.items():
            field = self.el(f"setting-{name}")
            field.clear()
            field.send_keys(value)

    def console_errors(self):
        return [e for e in self.d.get_log("browser") if e["level"] == "SEVERE"]

    def job_id(self):
        """The id of the job the live view follows, from its links."""
        href = self.d.execute_script(
            "const a = document.querySelector('#downloads a'); return a ? a.getAttribute('href') : null")
        assert href, "the live view offers no downloads"
        return href.split("/")[3]


def wall_sides(path, what):
    """Mean x of the red and of the green wall in a screenshot, as fractions of its width."""
    img = Image.open(path).convert("RGB")
    w, h = img.size
    px = img.load()
    red, green = [], []
    for y in range(0, h, 2):
        for x in range(0, w, 2):
            r, g, b = px[x, y]
            if r > 60 and r > 2 * g and r > 2 * b:
                red.append(x)
            elif g > 60 and g > 1.5 * r and g > 1.5 * b:
                green.append(x)
    n = (w // 2) * (h // 2)
    assert len(red) > 0.01 * n and len(green) > 0.01 * n, \
        f"{what}: too few red ({len(red)}) or green ({len(green)}) pixels of {n}; see {path}"
    return sum(red) / len(red) / w, sum(green) / len(green) / w


def view_difference(a_path, b_path, size=64):
    """Mean absolute difference of two screenshots, per channel in 0..255, both box-filtered to
    size × size (the two views draw at different resolutions, so edges never match pixel for pixel)."""
    a = Image.open(a_path).convert("RGB").resize((size, size), Image.BOX)
    b = Image.open(b_path).convert("RGB").resize((size, size), Image.BOX)
    return ImageStat.Stat(ImageChops.difference(a, b)).mean


def check_form(page):
    schema = page.server.json("/v1/settings")
    page.wait("the settings form", lambda: page.d.find_elements(By.ID, "setting-elements"))
    fields = page.d.find_elements(By.CSS_SELECTOR, "#settings-fields .field")
    assert len(fields) == len(schema["properties"]), (len(fields), len(schema["properties"]))
    elements = page.el("setting-elements")
    assert elements.get_attribute("max") == str(MAX_ELEMENTS), elements.get_attribute("max")
    # No fixed default: 20000, or planned for a time limit; the field says so and sends nothing.
    assert "default" not in schema["properties"]["elements"], schema["properties"]["elements"]
    assert elements.get_attribute("value") == "", elements.get_attribute("value")
    assert elements.get_attribute("placeholder") == "automatic", elements.get_attribute("placeholder")
    supersample = page.el("setting-supersample")
    assert supersample.get_attribute("value") == str(schema["properties"]["supersample"]["default"])
    tonemap = [o.get_attribute("value") for o in page.el("setting-tonemap").find_elements(By.TAG_NAME, "option")]
    assert tonemap == schema["properties"]["tonemap"]["enum"], tonemap


def check_cornell(page, stand_in):
    page.set_settings(QUICK)
    page.el("file-input").send_keys(str(CORNELL))
    page.wait("the chosen file", lambda: "cornell.gltf" in page.text("chosen"))
    # Clocks in the page: the click on Render, and the first snapshot image on screen.
    page.d.execute_script("""
        window.__t = {};
        document.getElementById('render').addEventListener('click', () => { window.__t.click = performance.now(); }, { capture: true, once: true });
        document.getElementById('snapshot').addEventListener('load', () => { window.__t.first ??= performance.now(); });
    """)
    page.el("render").click()
    page.wait("the job to converge", lambda: page.text("job-state") == "converged")
    job = page.server.json(f"/v1/jobs/{page.job_id()}")
    final = job["progress"]["snapshot"]
    page.wait("the final snapshot on screen", lambda: page.el("snapshot").get_attribute("data-snapshot") == str(final))
    page.wait("the final baked scene on screen",
              lambda: page.el("scene-canvas").get_attribute("data-snapshot") == str(final))
    t = page.d.execute_script("return window.__t")
    first_ms = t["first"] - t["click"]
    SHOTS.mkdir(parents=True, exist_ok=True)
    # The page as a person sees it after a render: settings folded, scrolled to the top.
    page.d.execute_script("document.getElementById('settings').open = false; window.scrollTo(0, 0)")
    page.d.save_screenshot(str(SHOTS / "page.png"))
    image, scene = SHOTS / "page-image-view.png", SHOTS / "page-3d-view.png"
    page.el("snapshot").screenshot(str(image))
    page.el("scene-canvas").screenshot(str(scene))
    for path, what in [(image, "the image view"), (scene, "the 3D view")]:
        red, green = wall_sides(path, what)
        assert red < 0.5 < green, f"{what}: the red wall is at {red:.2f} and the green at {green:.2f} of the width"
        print(f"  {what}: red wall at {red:.2f}, green wall at {green:.2f} of the width ({path})")
    if not stand_in:
        # The baked file drawn by three.js with the exposure and tone curve its extras name looks
        # as the PNG does: a wrong unit, exposure or curve shifts every pixel by tens of levels.
        diff = view_difference(image, scene)
        print(f"  3D view against the image view: mean difference {', '.join(f'{d:.1f}' for d in diff)} of 255 (R, G, B)")
        assert max(diff) < SAME_VIEW, f"the 3D view does not look as the image does: {diff}"
    print(f"  upload to first snapshot on screen: {first_ms:.0f} ms; {job['progress']['shots']} shots, "
          f"{job['progress']['elements']} elements, snapshot {final}" + (" (3D view: stand-in scene.glb)" if stand_in else ""))
    errors = page.console_errors()
    assert not errors, f"console errors: {errors}"


def check_cancel(page):
    page.set_settings(SLOW)
    page.el("cornell").click()
    page.wait("the Cornell box chosen", lambda: "Cornell" in page.text("chosen"))
    page.el("render").click()
    page.wait("the slow job to run", lambda: page.text("job-state") == "running" and page.text("stat-shots") not in ("—", "0"))
    job_id = page.job_id()
    # By keyboard: focus the button and press Enter.
    page.el("cancel").send_keys(Keys.ENTER)
    page.wait("the job to be cancelled", lambda: page.text("job-state") == "cancelled", timeout=30)
    job = page.server.json(f"/v1/jobs/{job_id}")
    assert job["state"] == "cancelled", job["state"]
    listed = page.d.find_element(By.CSS_SELECTOR, f"#job-list button[data-job='{job_id}'] .state")
    page.wait("the job list to say cancelled", lambda: listed.text == "cancelled" if listed.is_displayed() else False)
    errors = page.console_errors()
    assert not errors, f"console errors: {errors}"


def check_split(page):
    """A .gltf with its buffer in a file of its own, both picked at once (a name with a space, so
    the page must match the scene's percent-encoded URI to the file): the job gets both."""
    doc = json.loads(CORNELL.read_text())
    data = base64.b64decode(doc["buffers"][0]["uri"].split(",", 1)[1])
    doc["buffers"][0]["uri"] = "cornell%20data.bin"
    page.set_settings(QUICK)
    with tempfile.TemporaryDirectory() as tmp:
        scene, buffer = Path(tmp) / "split.gltf", Path(tmp) / "cornell data.bin"
        scene.write_text(json.dumps(doc))
        buffer.write_bytes(data)
        page.el("file-input").send_keys(f"{scene}\n{buffer}")
        page.wait("the chosen files", lambda: page.text("chosen") == "split.gltf and 1 other file")
        page.el("render").click()
        page.wait("the split scene to converge", lambda: page.text("job-state") == "converged")
    job = page.server.json(f"/v1/jobs/{page.job_id()}")
    assert job["scene"]["file"] == "split.gltf", job["scene"]
    assert job["scene"]["emitters"] > 0, job["scene"]
    assert not page.el("problem").is_displayed(), page.text("problem")
    errors = page.console_errors()
    assert not errors, f"console errors: {errors}"


def check_broken(page):
    broken = b"glTF\x02\x00\x00\x00\x10\x00\x00\x00not a scene at all"
    body, ctype = multipart("scene", "broken.glb", broken)
    status, headers, answer = page.server.request("/v1/jobs", "POST", body, {"Content-Type": ctype})
    assert status == 422 and headers["content-type"].startswith("application/problem+json"), (status, answer)
    expected = json.loads(answer)["detail"]
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "broken.glb"
        path.write_bytes(broken)
        page.el("file-input").send_keys(str(path))
        page.wait("the chosen file", lambda: "broken.glb" in page.text("chosen"))
        page.el("render").click()
        page.wait("the problem", lambda: page.el("problem").is_displayed())
    shown = page.el("problem").find_element(By.CLASS_NAME, "detail").text
    assert shown == expected, f"the page says {shown!r}, the server {expected!r}"
    print(f"  shown: {shown}")
    # The browser reports the refused request itself; nothing else may be an error.
    errors = [e for e in page.console_errors() if "status of 422" not in e["message"]]
    assert not errors, f"console errors: {errors}"


def check_phone(page):
    page.d.set_window_size(390, 1600)
    page.wait("the narrow layout", lambda: page.d.execute_script("return window.innerWidth") <= 400, timeout=10)
    wide = page.d.execute_script("return document.documentElement.scrollWidth - window.innerWidth")
    assert wide <= 0, f"the page is {wide} px wider than a phone's window"
    page.d.save_screenshot(str(SHOTS / "page-phone.png"))
    errors = page.console_errors()
    assert not errors, f"console errors: {errors}"


def main():
    server = Server()
    status, _, body = server.request(f"/v1/jobs/{uuid.uuid4()}/scene.glb")
    no_route = status == 404 and b"urn:hemirad:problem:no-route" in body
    driver, profile = browser()
    passed, failed = 0, 0
    try:
        if no_route:
            print("scene.glb: this server has no such route yet; the 3D view is checked on a stand-in file "
                  "made by this test (the Cornell box with its base colours as COLOR_0, unlit)")
            script = STAND_IN_SCRIPT % base64.b64encode(stand_in_glb()).decode()
            driver.execute_cdp_cmd("Page.addScriptToEvaluateOnNewDocument", {"source": script})
        driver.get(server.base + "/")
        page = Page(driver, server)
        checks = [("the settings form is the server's", check_form),
                  ("the Cornell box converges in both views", lambda p: check_cornell(p, no_route)),
                  ("cancel stops a slow job", check_cancel),
                  ("a .gltf with its .bin picked together renders", check_split),
                  ("a broken file shows the server's reason", check_broken),
                  ("the page fits a phone", check_phone)]
        for name, check in checks:
            try:
                check(page)
                passed += 1
                print(f"ok: {name}")
            except Exception:
                failed += 1
                print(f"FAILED: {name}")
                traceback.print_exc()
                driver.save_screenshot(str(Path(tempfile.gettempdir()) / "hemirad-browser-failure.png"))
    finally:
        driver.quit()
        server.stop()
        shutil.rmtree(profile, ignore_errors=True)
    print(f"{passed} passed, {failed} failed")
    if failed:
        print(f"server log: {server.log.name}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
