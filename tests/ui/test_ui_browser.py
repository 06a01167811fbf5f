"""The web page in a real headless Chromium against the real API, Redis and a worker.

A user with only the key uploads a generated drive (one connection dropped on the way),
starts a job with the defaults, watches it reach 100 %, inspects the map (checked on the
pixels drawn, not only the DOM), the error plot, the video, and downloads an artefact; a
second job is canceled and deleted; a wrong key gets a clear message; a second key sees
nothing of the first key's.
"""

from __future__ import annotations

import hashlib
import json
import re
import shutil
import tarfile
import time
import zipfile
from pathlib import Path
from typing import Any

import httpx
import pytest
from pagekit import PageWatch, colour_counts, login, shot
from shared_paths import CARMEN
from svc_harness import KEYS, Worker

from service.client import SlamClient

pytestmark = pytest.mark.slow

ALICE, BOB = KEYS["alice"], KEYS["bob"]


def _api(url: str, key: str) -> httpx.Client:
    return httpx.Client(base_url=url, headers={"Authorization": f"Bearer {key}"}, timeout=30)


def _progress(page: Any) -> float:
    text = page.text_content("#job-facts [data-progress]") or ""
    return float(text.split()[0]) if text.strip() else -1.0


def _map_pixels(page: Any) -> dict[str, int]:
    """Colour counts of the map as drawn, the controls (white boxes) masked out."""
    controls = page.locator("#result-map .leaflet-control")
    png = page.locator("#result-map").screenshot(mask=[controls], mask_color="#ff00ff")
    return colour_counts(png)


def _state(page: Any) -> str:
    return page.get_attribute("#job-facts [data-state]", "data-state") or ""


def test_upload_run_watch_and_inspect(
    browser: Any, api_url: str, worker: Worker, drive: Path, drive_archive: Path
) -> None:
    context = browser.new_context(viewport={"width": 1280, "height": 900}, accept_downloads=True)
    page = context.new_page()
    watch = PageWatch.attach(page)

    # A connection drops during the second part; the page asks the offset and resumes.
    parts: list[str] = []

    def drop_second_part(route: Any) -> None:
        parts.append(route.request.url)
        if len(parts) == 2:
            route.abort("connectionreset")
        else:
            route.continue_()

    page.route("**/v1/datasets/uploads/*/parts*", drop_second_part)
    login(page, api_url, ALICE, "#/datasets")
    page.wait_for_selector("#upload-form")
    page.set_input_files("#upload-file", str(drive_archive))
    page.click("#upload-start")
    page.wait_for_selector("[data-facts]", timeout=60_000)
    shot(page, "01-uploaded")
    facts = page.text_content("[data-facts]") or ""
    assert "1500 × 286 beams" in facts and "ground truth" in facts
    size = drive_archive.stat().st_size
    assert len(parts) >= 3 and size > 2 * (256 << 10), "the upload did not take several parts"
    with _api(api_url, ALICE) as api:
        datasets = api.get("/v1/datasets").json()["data"]
    uploaded = next(d for d in datasets if d["name"] == "drive")
    assert uploaded["sha256"] == hashlib.sha256(drive_archive.read_bytes()).hexdigest()

    # The form comes from the schema; defaults are sent as an empty params object.
    page.click("text=Start a job on it")
    page.wait_for_selector("#param-form [data-row='particles']")
    effective = json.loads(page.text_content("#effective-params") or "{}")
    assert effective["particles"] == 100 and effective["texture"]["sgbm"]["block_size"] == 5
    body = json.loads(page.text_content("#request-body") or "{}")
    assert body == {"dataset_id": uploaded["id"], "params": {}}
    assert page.get_attribute("#param-particles", "max") == "100000"
    shot(page, "02-form")
    page.click("#job-submit")
    page.wait_for_selector("#job-facts")

    # Progress arrives live (server-sent events) up to 100 %, with values in between.
    seen: list[float] = []
    preview_seen = False
    deadline = time.monotonic() + 240
    while _state(page) != "succeeded":
        assert time.monotonic() < deadline, f"job did not finish; progress seen {seen}"
        assert _state(page) not in {"failed", "canceled"}, page.text_content("#job-summary")
        value = _progress(page)
        if value >= 0 and (not seen or value != seen[-1]):
            seen.append(value)
        # looked for on every poll, not only when the progress moves: a fast job's chunks
        # leave the preview on screen for a few polls only
        if 0 < value < 100 and not preview_seen and not page.is_hidden("#live-preview"):
            preview_seen = True
            shot(page, "03-running")
        time.sleep(0.05)
    assert _progress(page) == 100.0
    assert any(0 < v < 100 for v in seen), f"no intermediate progress shown: {seen}"
    assert seen == sorted(seen), f"progress went backwards: {seen}"
    assert preview_seen, "the live preview never appeared while the job ran"
    assert [u for u in watch.urls if u.endswith("/events")], "the page did not use the events"

    # The map viewer: occupancy cells, the SLAM path, toggles, scale bar, cursor in metres.
    page.wait_for_selector("#result-map[data-ready='yes']", timeout=60_000)
    map_box = page.locator("#result-map")
    map_box.scroll_into_view_if_needed()
    time.sleep(0.5)
    counts = _map_pixels(page)
    shot(page, "04-results")
    assert counts["occupied"] > 200, counts
    assert counts["free"] > 2000, counts
    assert counts["unknown"] > 2000, counts
    assert counts["slam"] > 50, counts
    # Zoomed out, the grid is drawn from pooled blocks (an occupied cell wins): walls stay.
    for _ in range(2):
        page.click("a.leaflet-control-zoom-out")
        time.sleep(0.4)
    assert _map_pixels(page)["occupied"] > 50
    for _ in range(2):
        page.click("a.leaflet-control-zoom-in")
        time.sleep(0.4)
    page.locator(".leaflet-control-layers label", has_text="SLAM path").click()
    time.sleep(0.3)
    without_path = _map_pixels(page)
    assert without_path["slam"] < counts["slam"] / 10, (counts, without_path)
    page.locator(".leaflet-control-layers label", has_text="Occupancy").click()
    time.sleep(0.3)
    assert _map_pixels(page)["occupied"] < counts["occupied"] / 10
    assert re.fullmatch(
        r"\d+ (m|km)", (page.text_content(".leaflet-control-scale-line") or "").strip()
    )

    job_id = page.url.rsplit("/", 1)[-1]
    with _api(api_url, ALICE) as api:
        meta = api.get(f"/v1/jobs/{job_id}/artifacts/occupancy.json").json()
        summary = api.get(f"/v1/jobs/{job_id}/artifacts/summary.json").json()
        artifacts = {a["name"]: a for a in api.get(f"/v1/jobs/{job_id}/artifacts").json()["data"]}
    box = map_box.bounding_box()
    assert box is not None
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    readout = page.text_content(".map-cursor") or ""
    match = re.fullmatch(r"x (-?[\d.]+) m, y (-?[\d.]+) m", readout.strip())
    assert match, readout
    (ox, oy), res, (rows, cols) = meta["origin"], meta["resolution"], meta["shape"]
    assert ox - 50 <= float(match[1]) <= ox + cols * res + 50
    assert oy - 50 <= float(match[2]) <= oy + rows * res + 50

    # The error plot is computed in the page from the TUM files and the ground truth:
    # the same RMSE as the worker's summary.
    plot = page.locator("#error-plot")
    rmse_page = float(plot.get_attribute("data-rmse-slam") or "nan")
    rmse_dr = float(plot.get_attribute("data-rmse-dead-reckoning") or "nan")
    error = summary["trajectory_error"]
    assert rmse_page == pytest.approx(error["slam"]["aligned"]["rmse"], abs=2e-4)
    assert rmse_dr == pytest.approx(error["dead_reckoning"]["aligned"]["rmse"], abs=2e-4)
    assert plot.locator("polyline.series").count() == 2
    if "profile" in summary:  # the run profile chosen from the data, and why
        shown = page.text_content("#summary") or ""
        assert f"Profile '{summary['profile']['name']}'" in shown, shown

    # The video plays in the browser (metadata decoded, a duration).
    page.wait_for_function(
        "() => { const v = document.getElementById('result-video'); "
        "return v && v.readyState >= 1 && v.duration > 0; }",
        timeout=20_000,
    )

    # Every artefact has a download link; one downloaded file is the artefact's bytes.
    listed = set(
        page.eval_on_selector_all("[data-download]", "els => els.map(e => e.dataset.download)")
    )
    assert set(artifacts) <= listed
    with page.expect_download() as download_info:
        page.click("[data-download='trajectory.tum']")
    saved = Path(download_info.value.path())
    assert hashlib.sha256(saved.read_bytes()).hexdigest() == artifacts["trajectory.tum"]["sha256"]
    shot(page, "05-results-after-toggles")

    # Optional endpoints (issue 15) are used where the API has them, hidden where not.
    with _api(api_url, ALICE) as api:
        has_log = api.get(f"/v1/jobs/{job_id}/log").status_code == 200
        has_zip = api.head(f"/v1/jobs/{job_id}/artifacts.zip").status_code != 404
    assert page.is_visible("#job-log") == has_log
    if has_log:
        assert "stage" in (page.text_content("#job-log-text") or "")
    assert (page.locator("#download-all").count() == 1) == has_zip
    if has_zip:
        with page.expect_download() as zip_info:
            page.click("#download-all")
        with zipfile.ZipFile(zip_info.value.path()) as bundle:
            assert set(bundle.namelist()) >= set(artifacts)

    # The key stayed in this tab's session storage only.
    assert page.evaluate("() => sessionStorage.getItem('slam.apiKey')") == ALICE
    assert page.evaluate("() => localStorage.length + document.cookie.length") == 0
    watch.assert_clean(ALICE)
    context.close()


def test_cancel_and_delete_a_second_job(
    browser: Any, api_url: str, worker: Worker, alice_dataset: dict[str, Any]
) -> None:
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    watch = PageWatch.attach(page)
    # An API without the events endpoint: the page follows the job by polling instead.
    page.route("**/v1/jobs/*/events", lambda route: route.fulfill(status=404, body="{}"))
    login(page, api_url, ALICE, f"#/new/{alice_dataset['id']}")
    page.wait_for_selector("#param-form [data-row='particles']")
    # Slow chunks (many particles, few scans each), so it is running when canceled.
    page.fill("#param-particles", "1500")
    # A field set to its default is sent too (a profile fills only the fields not sent).
    page.click("details[data-group='Occupancy grid'] > summary")
    page.fill("#param-resolution", "0.2")
    page.click(
        "details[data-group='Service'] > summary"
    )  # groups other than the first start closed
    page.fill("#param-chunk_scans", "25")
    body = json.loads(page.text_content("#request-body") or "{}")
    assert body["params"] == {"particles": 1500, "resolution": 0.2}
    assert body["chunk_scans"] == 25
    page.click("#job-submit")
    page.wait_for_selector("#job-facts")
    page.wait_for_selector("#job-cancel:not([disabled])")
    page.click("#job-cancel")
    page.wait_for_selector("#job-facts [data-state='canceled']", timeout=120_000)
    shot(page, "06-canceled")
    job_id = page.url.rsplit("/", 1)[-1]
    with _api(api_url, ALICE) as api:
        assert api.get(f"/v1/jobs/{job_id}").json()["state"] == "canceled"
    polls = [u for u in watch.urls if u.endswith(f"/v1/jobs/{job_id}")]
    assert len(polls) >= 2, "the page did not poll the job after the events endpoint was missing"
    page.click("#job-delete")
    page.click("#job-delete")  # the second click confirms
    page.wait_for_selector("#jobs-table")
    assert page.locator(f"[data-job='{job_id}']").count() == 0
    with _api(api_url, ALICE) as api:
        assert api.get(f"/v1/jobs/{job_id}").status_code == 404
    watch.assert_clean(ALICE)
    context.close()


def test_wrong_key_is_refused_with_a_clear_message(browser: Any, api_url: str) -> None:
    context = browser.new_context()
    page = context.new_page()
    watch = PageWatch.attach(page)
    page.goto(f"{api_url}/ui/#/jobs")
    assert page.is_visible("#api-key"), "without a key the page must ask for one"
    wrong = "not-a-valid-key-42"
    page.fill("#api-key", wrong)
    page.click("text=Use this key")
    alert = page.wait_for_selector("[role='alert']")
    text = alert.text_content() or ""
    shot(page, "07-wrong-key")
    assert "invalid API key" in text and "Enter a valid API key" in text, text
    assert page.evaluate("() => sessionStorage.getItem('slam.apiKey')") is None
    assert page.is_visible("#api-key") and page.is_hidden("#nav")
    watch.assert_clean(wrong)
    context.close()


def test_validation_error_names_file_and_line(
    browser: Any, api_url: str, drive: Path, tmp_path: Path
) -> None:
    broken = tmp_path / "broken"
    shutil.copytree(drive, broken)
    lidar = broken / "sensor_data" / "lidar.csv"
    lines = lidar.read_text().splitlines(keepends=True)
    cells = lines[11].split(",")
    cells[4] = "abc"
    lines[11] = ",".join(cells)
    lidar.write_text("".join(lines))
    archive = tmp_path / "broken.tar.gz"
    with tarfile.open(archive, "w:gz") as tar:
        tar.add(broken, arcname="broken")

    context = browser.new_context()
    page = context.new_page()
    watch = PageWatch.attach(page)
    login(page, api_url, ALICE, "#/datasets")
    page.set_input_files("#upload-file", str(archive))
    page.click("#upload-start")
    alert = page.wait_for_selector("#upload-status [role='alert']", timeout=60_000)
    text = alert.text_content() or ""
    shot(page, "08-invalid-dataset")
    assert "lidar.csv" in text and "line 12" in text and "'abc'" in text, text
    watch.assert_clean(ALICE)
    context.close()


def test_second_key_sees_nothing_of_the_first(
    browser: Any, api_url: str, alice_dataset: dict[str, Any], ui_root: Path
) -> None:
    with SlamClient(api_url, ALICE) as alice:
        job = alice.create_job(alice_dataset["id"], {"particles": 20, "max_scans": 50})
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    watch = PageWatch.attach(page)

    # Alice sees her job (so the check below can fail).
    login(page, api_url, ALICE)
    page.wait_for_selector(f"[data-job='{job['id']}']")
    page.click("#sign-out")

    login(page, api_url, BOB)
    page.wait_for_selector("text=No jobs yet for this key")
    assert page.locator(f"[data-job='{job['id']}']").count() == 0
    assert job["id"] not in (page.text_content("main") or "")
    page.goto(f"{api_url}/ui/#/datasets")
    page.wait_for_selector("#datasets :is(table, .notice)")
    assert alice_dataset["id"] not in (page.text_content("main") or "")
    # Opening her job or her dataset by address shows the API's refusal and nothing else.
    page.goto(f"{api_url}/ui/#/jobs/{job['id']}")
    alert = page.wait_for_selector("#job-summary [role='alert']")
    assert (alert.text_content() or "").strip() == f"no job {job['id']}"
    assert page.locator("#job-facts").count() == 0
    page.goto(f"{api_url}/ui/#/new/{alice_dataset['id']}")
    alert = page.wait_for_selector("#job-status [role='alert']")
    assert f"no dataset {alice_dataset['id']}" in (alert.text_content() or "")
    assert page.locator("[data-facts]").count() == 0
    shot(page, "09-second-key")
    watch.assert_clean(BOB)
    context.close()
    # Nor did any key reach the server's or the worker's log.
    logs = sorted(ui_root.glob("*.log"))
    assert [p.name for p in logs if p.name == "uvicorn.log"], logs
    for log in logs:
        text = log.read_text(errors="replace")
        assert ALICE not in text and BOB not in text, f"a key is in {log.name}"


def test_form_shows_the_profile_chosen_from_the_data(browser: Any, api_url: str) -> None:
    """A real indoor laser log: the form's effective parameters are those of the profile
    'auto' picks for it (the dataset's facts), except what the user sets."""
    log = CARMEN / "aces-corrected.log.gz"
    if not log.is_file():
        pytest.fail(f"the shared CARMEN logs are missing: {log}")
    with SlamClient(api_url, ALICE) as alice:
        dataset = alice.upload(log, name="aces")
    profile = dataset["facts"]["profile"]
    assert profile["name"] == "indoor" and profile["applied"]["resolution"] == 0.05
    context = browser.new_context(viewport={"width": 1280, "height": 900})
    page = context.new_page()
    watch = PageWatch.attach(page)
    login(page, api_url, ALICE, f"#/new/{dataset['id']}")
    page.wait_for_selector("#param-form [data-row='particles']")
    assert "indoor" in (page.text_content("[data-facts]") or "")
    effective = json.loads(page.text_content("#effective-params") or "{}")
    assert effective["profile"] == "indoor"
    assert {k: effective[k] for k in profile["applied"]} == profile["applied"]
    assert "picked by 'auto'" in (page.text_content("#profile-note") or "")
    # What the user sets wins over the profile, and is sent.
    page.click("details[data-group='Occupancy grid'] > summary")
    page.fill("#param-resolution", "0.1")
    effective = json.loads(page.text_content("#effective-params") or "{}")
    assert effective["resolution"] == 0.1 and effective["max_range"] == 40.0
    body = json.loads(page.text_content("#request-body") or "{}")
    assert body["params"] == {"resolution": 0.1}
    shot(page, "10-indoor-profile")
    watch.assert_clean(ALICE)
    context.close()
