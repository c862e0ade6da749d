"""The operators' console in a real browser (Debian's headless Chromium, driven by Selenium),
against a live server on loopback with seeded libraries.

One browser session walks the pages as an operator would: sign in, every page renders its data,
a settings change, a merge and an import through the page change the library as the API says,
an agent key sees read-only pages, an agent id holding markup renders inert (one holding
bidirectional formatting characters shows them as escapes), and the browser's console records no
CSP violation and no error.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from assetbridge.schemas.library import BIDI_RANGES
from assetbridge.server.settings import Settings
from tests.support import browser
from tests.support.bodies import DIM, asset_body, make_library
from tests.support.live import ADMIN_KEY, LiveServer

POLICY = (
    "default-src 'none'; script-src 'self'; style-src 'self'; connect-src 'self'; img-src 'self' data:; "
    "frame-ancestors 'none'; base-uri 'none'; form-action 'none'"
)
MARKUP = '<img src=x onerror="window.__pwned=1"><b>bold</b>'


@pytest.fixture(scope="module")
def site(tmp_path_factory):
    """A live server with libraries 'fleet' (12 assets from 3 agents, one agent id holding markup,
    source statistics), 'donor' (to merge) and an export of 'parcel' (to import)."""
    url = f"sqlite:///{tmp_path_factory.mktemp('console') / 'assetbridge.db'}"
    live = LiveServer(Settings(database_url=url, admin_key=ADMIN_KEY)).start()
    rng = np.random.default_rng(0)
    with live.client() as admin:
        for name, k_max in (("fleet", 10), ("donor", 4), ("parcel", 4)):
            make_library(admin, name, k_max=k_max)
        agents = ["robot-a", "robot-b", MARKUP]
        for i in range(12):
            admin.post("/v1/libraries/fleet/assets", json=asset_body(rng, agent_id=agents[i % 3]))
        for _ in range(3):
            admin.post("/v1/libraries/donor/assets", json=asset_body(rng, agent_id="donor-bot"))
            admin.post("/v1/libraries/parcel/assets", json=asset_body(rng, agent_id="parcel-bot"))
        admin.put("/v1/libraries/fleet/source-stats", json={"layers": [{"mean": [0.0] * DIM, "std": [1.0] * DIM}]})
        q = {"mean": [0.0] * DIM, "std": [1.0] * DIM}
        for _ in range(4):
            admin.post("/v1/libraries/fleet/bridge", json=q)
        parcel = tmp_path_factory.mktemp("files") / "parcel.safetensors"
        parcel.write_bytes(admin.get("/v1/libraries/parcel/export").content)
        agent_key = admin.post("/v1/keys", json={"role": "agent", "libraries": ["fleet"]}).json()
    yield {"server": live, "parcel": parcel, "agent": agent_key}
    live.stop()


@pytest.fixture(scope="module")
def driver(site):
    browser.require()
    chrome = browser.chromium()
    yield chrome
    chrome.quit()


def console_problems(driver) -> list[str]:
    """Errors and CSP violations the browser's console recorded since the last call."""
    return [
        entry["message"]
        for entry in driver.get_log("browser")
        if entry["level"] in ("SEVERE", "ERROR") or "Content Security Policy" in entry["message"]
    ]


def api(site, key: str = ADMIN_KEY):
    return site["server"].client(key)


def sign_in(driver, site, key: str) -> None:
    browser.sign_in(driver, site["server"].url, key)


def text(driver, element_id: str) -> str:
    return driver.find_element("id", element_id).text


def test_the_console_is_served_under_a_strict_policy(site):
    with api(site, None) as anon:
        page = anon.get("/console/")
        assert page.status_code == 200 and "app.js" in page.text
        assert page.headers["content-security-policy"] == POLICY
        assert page.headers["x-content-type-options"] == "nosniff"
        script = anon.get("/console/app.js")
        assert script.headers["content-type"].startswith("text/javascript")
        assert script.headers["content-security-policy"] == POLICY
        moved = anon.get("/console", follow_redirects=False)
        assert moved.status_code in (307, 308) and moved.headers["location"] == "console/"
    # no CDN, no inline script, no innerHTML: the page loads only what this server serves
    for name in ("index.html", "app.js", "api.js", "ui.js"):
        source = (browser_root() / name).read_text()
        assert "http://" not in source.replace("http://www.w3.org/2000/svg", "") and "https://" not in source
        assert "innerHTML" not in source and "insertAdjacentHTML" not in source and "eval(" not in source


def test_the_console_modules_parse():
    """A syntax error in a module leaves a blank page: node checks each one (where node is installed)."""
    import shutil
    import subprocess

    node = shutil.which("node")
    if node is None:
        pytest.skip("node is not installed (the browser test loads the modules too)")
    for module in sorted(browser_root().glob("*.js")):
        run = subprocess.run(
            [node, "--input-type=module", "--check"], stdin=module.open(), capture_output=True, text=True
        )
        assert run.returncode == 0, (module.name, run.stderr)


def browser_root():
    from pathlib import Path

    return Path(__file__).resolve().parents[2] / "server" / "console"


def test_an_operator_walks_every_page(site, driver):
    base = site["server"].url + "/console/"
    sign_in(driver, site, ADMIN_KEY)
    assert text(driver, "signed-in") == "key env-admin · admin · all libraries"

    # libraries, with search
    names = [row.text.split()[0] for row in driver.find_elements("css selector", "#libraries tbody tr")]
    assert names == ["donor", "fleet", "parcel"]
    browser.visit(driver, base + "#/libraries?q=fle")
    assert [r.text.split()[0] for r in driver.find_elements("css selector", "#libraries tbody tr")] == ["fleet"]

    # one library: the overview says its health
    browser.visit(driver, base + "#/library/fleet")
    assert text(driver, "size") == "10 / 10" and text(driver, "submissions") == "12"
    assert "at its budget" in text(driver, "budget")

    # assets: sort, filter, paging; the markup agent id is text, not elements
    browser.visit(driver, base + "#/library/fleet/assets?sort=count&dir=desc")
    rows = driver.find_elements("css selector", "#assets tbody tr")
    assert len(rows) == 10
    counts = [int(r.find_elements("tag name", "td")[1].text) for r in rows]
    assert counts == sorted(counts, reverse=True) and sum(counts) == 12
    assert MARKUP in [e.text for e in driver.find_elements("css selector", "#assets .agent")]
    assert driver.find_elements("css selector", "#assets img, #assets b") == []
    assert driver.execute_script("return window.__pwned === undefined")
    browser.visit(driver, base + "#/library/fleet/assets?agent=robot-a")
    agents = {e.text for e in driver.find_elements("css selector", "#assets .agent")}
    assert agents == {"robot-a"}

    # the asset map: one dot per asset, the source marked; a click shows neighbours and provenance
    browser.visit(driver, base + "#/library/fleet/map")
    dots = driver.find_elements("css selector", "#map circle.dot")
    assert len(dots) == 10 and driver.find_elements("id", "source-mark")
    dots[0].click()
    browser.settle(driver)
    browser.wait_for(driver, lambda d: d.find_elements("css selector", "#neighbours tbody tr"), what="neighbours")
    assert len(driver.find_elements("css selector", "#neighbours tbody tr")) == 5
    assert "added by key env-admin" in text(driver, "provenance")
    assert driver.find_elements("css selector", "#history tbody tr")
    asset_id = text(driver, "detail-id")
    with api(site) as admin:
        assert admin.get(f"/v1/libraries/fleet/assets/{asset_id}").status_code == 200

    # the bridge explorer: an asset's statistics as the target, exact and paper side by side
    browser.visit(driver, base + f"#/library/fleet/bridge?asset={asset_id}")
    browser.wait_for(driver, lambda d: d.find_elements("css selector", "#weights tbody tr"), what="bridge weights")
    exact_j = float(text(driver, "exact-residual").split("·")[1])
    paper_j = float(text(driver, "paper-residual").split("·")[1])
    assert exact_j <= paper_j * 1.01  # the exact solve minimises J (shown to 3 digits)
    with api(site) as admin:
        target = admin.get(
            f"/v1/libraries/fleet/assets/{asset_id}", params={"include": "tensors", "encoding": "list"}
        ).json()
        answer = admin.post("/v1/libraries/fleet/bridge", json={"mean": target["mean"], "std": target["std"]}).json()
        paper = admin.post(
            "/v1/libraries/fleet/bridge", json={"mean": target["mean"], "std": target["std"], "method": "paper"}
        ).json()
    top = max(answer["weights"], key=answer["weights"].get)
    rows = driver.find_elements("css selector", "#weights tbody tr")
    first_row = rows[0].find_elements("tag name", "td")
    assert top.startswith(first_row[0].text) and abs(float(first_row[2].text) - answer["weights"][top]) < 1e-2
    mixed = {i for b in (answer, paper) for i, w in b["weights"].items() if w > 0}
    assert len(rows) == min(20, len(mixed))  # the assets either method mixes, the heaviest 20 at most

    # activity: the chart and the audit trail, filters kept in the URL
    browser.visit(driver, base + "#/library/fleet/activity?interval=minute&kind=asset_merged")
    assert driver.find_elements("css selector", "#activity-chart rect")
    kinds = {
        r.find_elements("tag name", "td")[2].text for r in driver.find_elements("css selector", "#events tbody tr")
    }
    assert kinds == {"asset_merged"}
    assert "kind=asset_merged" in driver.current_url

    # keys: a new secret shown once
    browser.visit(driver, base + "#/keys")
    driver.find_element("id", "key-scope").send_keys("fleet")
    driver.find_element("css selector", "#create-key button").click()
    secret = browser.wait_for(driver, lambda d: d.find_elements("id", "secret"), what="the new key")[0].text
    assert secret.startswith("ab_")
    with api(site, secret) as fresh:
        assert fresh.get("/v1/libraries/fleet").status_code == 200
    assert console_problems(driver) == []


def test_settings_merge_and_import_through_the_page_change_the_library(site, driver):
    base = site["server"].url + "/console/"
    sign_in(driver, site, ADMIN_KEY)
    browser.visit(driver, base + "#/library/fleet")
    field = driver.find_element("id", "set-k_max")
    field.clear()
    field.send_keys("8")
    driver.find_element("id", "save-settings").click()
    confirm = browser.wait_for(driver, lambda d: d.find_elements("id", "confirm-k_max"), what="the confirmation")[0]
    assert "merges 2 pairs" in confirm.text
    driver.find_element("id", "confirm-yes").click()
    browser.wait_for(driver, lambda d: text(d, "size") == "8 / 8", what="the new size")
    with api(site) as admin:
        library = admin.get("/v1/libraries/fleet").json()
    assert (library["k_max"], library["size"], library["submissions"]) == (8, 8, 12)

    browser.visit(driver, base + "#/library/fleet/transfer")
    driver.find_element("css selector", "#merge-sources option[value=donor]").click()
    driver.find_element("id", "merge").click()
    done = browser.wait_for(driver, lambda d: d.find_elements("id", "transfer-done"), what="the merge")[0].text
    with api(site) as admin:
        library = admin.get("/v1/libraries/fleet").json()
    assert library["submissions"] == 15 and f"version {library['version']}" in done

    driver.find_element("id", "import-file").send_keys(str(site["parcel"]))
    driver.find_element("id", "import").click()
    browser.wait_for(driver, lambda d: "Imported parcel" in text(d, "transfer-done"), what="the import")
    with api(site) as admin:
        library = admin.get("/v1/libraries/fleet").json()
        kinds = [
            e["kind"] for e in admin.get("/v1/libraries/fleet/events", params={"kind": "imported"}).json()["items"]
        ]
    assert library["submissions"] == 18 and kinds == ["imported"]

    browser.visit(driver, base + "#/library/fleet/snapshots")
    reasons = {
        r.find_elements("tag name", "td")[2].text for r in driver.find_elements("css selector", "#snapshots tbody tr")
    }
    assert {"before_merge", "before_import"} <= reasons
    assert console_problems(driver) == []


def test_an_agent_key_sees_read_only_pages(site, driver):
    base = site["server"].url + "/console/"
    sign_in(driver, site, site["agent"]["key"])
    assert text(driver, "signed-in") == f"key {site['agent']['id']} · agent · fleet"
    assert [r.text.split()[0] for r in driver.find_elements("css selector", "#libraries tbody tr")] == ["fleet"]
    assert [a.text for a in driver.find_elements("css selector", "#nav a")] == ["Libraries"]
    browser.visit(driver, base + "#/library/fleet")
    assert driver.find_elements("id", "settings") == []
    tabs = {a.get_attribute("id") for a in driver.find_elements("css selector", ".tabs a")}
    assert "tab-transfer" not in tabs and "tab-snapshots" not in tabs
    for view in ("#/keys", "#/library/fleet/activity", "#/library/fleet/transfer", "#/library/fleet/snapshots"):
        browser.visit(driver, base + view)
        assert driver.find_elements("id", "needs-admin"), view
    browser.visit(driver, base + "#/library/fleet/map")
    driver.find_elements("css selector", "#map circle.dot")[0].click()
    browser.settle(driver)
    browser.wait_for(driver, lambda d: d.find_elements("css selector", "#neighbours tbody tr"), what="neighbours")
    assert "shown to admin keys" in text(driver, "provenance")
    assert console_problems(driver) == []


def test_bidirectional_formatting_in_stored_names_shows_as_escapes(site, driver):
    """The server refuses bidirectional formatting characters in new names, but a database written before
    it did may hold them: the console shows them as escapes, so "\\u202e1-tobor" cannot pass for robot-1."""
    import sqlalchemy

    hostile = "\u202e1-tobor"
    engine = sqlalchemy.create_engine(site["server"].settings.database_url)
    with engine.begin() as conn:
        parcel = conn.execute(sqlalchemy.text("select id from libraries where name = 'parcel'")).scalar_one()
        conn.execute(
            sqlalchemy.text("update assets set agent_id = :a where library_id = :l"), {"a": hostile, "l": parcel}
        )
        conn.execute(
            sqlalchemy.text("update libraries set feature_space = :s where id = :l"), {"s": "duet\u2067x", "l": parcel}
        )
    engine.dispose()
    sign_in(driver, site, ADMIN_KEY)
    browser.visit(driver, site["server"].url + "/console/#/library/parcel/assets")
    browser.wait_for(driver, lambda d: d.find_elements("css selector", "#assets .agent"), what="assets")
    agents = {e.text for e in driver.find_elements("css selector", "#assets .agent")}
    assert agents == {"\\u202e1-tobor"}, agents
    browser.visit(driver, site["server"].url + "/console/#/library/parcel")
    page = driver.find_element("tag name", "body").text
    assert "duet\\u2067x" in page and "\u2067" not in page and "\u202e" not in page
    # in an input's value: a filter filled in from a link shows the escape, and filters by the character
    browser.visit(driver, site["server"].url + "/console/#/library/parcel/assets?agent=%E2%80%AE1-tobor")
    browser.wait_for(driver, lambda d: d.find_elements("css selector", "#assets .agent"), what="filtered assets")
    field = driver.find_element("id", "agent-filter")
    assert field.get_property("value") == "\\u202e1-tobor"
    assert {e.text for e in driver.find_elements("css selector", "#assets .agent")} == {"\\u202e1-tobor"}
    browser.visit(driver, site["server"].url + "/console/#/library/parcel/assets")
    driver.execute_script(  # typed as the page shows it: the same filter
        """const f = document.getElementById("agent-filter"); f.value = arguments[0];
        f.dispatchEvent(new Event("change"));""",
        "\\u202e1-tobor",
    )
    browser.wait_for(driver, lambda d: "agent=%E2%80%AE1-tobor" in d.current_url, what="the filter in the URL")
    # in an attribute: every shown attribute escapes them (a title, a download's file name); a link's target not
    shown = driver.execute_async_script(
        """
        const done = arguments[arguments.length - 1];
        import(new URL("ui.js", document.baseURI).href).then(({ h }) => {
          const title = h("span", { title: "\u202e1-tobor" }).getAttribute("title");
          const file = h("a", { download: "lib\u202egpj.exe" }).getAttribute("download");
          const link = h("a", { href: "#/x\u202e" }).getAttribute("href");
          const option = h("option", { value: "\u202ename" }).value;
          done([title, file, link, option]);
        });
        """
    )
    assert shown == ["\\u202e1-tobor", "lib\\u202egpj.exe", "#/x\u202e", "\u202ename"], shown
    assert console_problems(driver) == []
    script = (Path(__file__).parents[2] / "server" / "console" / "ui.js").read_text()
    assert f"const BIDI = /[{BIDI_RANGES}]/g;" in script  # the console escapes what the server refuses
