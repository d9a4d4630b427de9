"""The report in a real browser: headless Chromium renders ``report.html`` served over HTTP.

A probe script, put in a copy of the page (in ``<head>``, so it sees errors of the page's own
script), waits for the page to load, then checks that every image decoded, that every link
resolves (in-page anchors exist, files answer HTTP 200), that nothing was logged as an error,
and that the per-trial table filters and sorts; it writes its findings into the DOM, which
``chromium --dump-dom`` prints. Skipped, with the reason, when no Chromium can be found
(``make test`` installs Debian's ``chromium`` where apt-get is available).
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import subprocess
import threading
from collections.abc import Iterator
from http.server import SimpleHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path

import pandas as pd
import pytest

from preshape.analysis.manifest import trial_figure_name
from preshape.analysis.report import fmt_p
from tests.analysis.conftest import copy_report

PROBE = r"""
<script>
(function () {
  var errors = [];
  window.addEventListener('error', function (e) { errors.push('error: ' + e.message); });
  var original = console.error;
  console.error = function () {
    errors.push('console.error: ' + Array.prototype.join.call(arguments, ' '));
    original.apply(console, arguments);
  };
  window.addEventListener('load', function () {
    var out = {errors: errors, images: [], links: [], filter: {}, sort: {}};
    document.querySelectorAll('img').forEach(function (img) {
      out.images.push({alt: img.alt, ok: img.complete && img.naturalWidth > 0});
    });
    var checks = Array.prototype.map.call(document.querySelectorAll('a[href]'), function (a) {
      var href = a.getAttribute('href');
      if (href.charAt(0) === '#') {
        return Promise.resolve({href: href, ok: !!document.getElementById(href.slice(1))});
      }
      return fetch(href, {method: 'HEAD'}).then(function (r) {
        return {href: href, ok: r.ok, status: r.status};
      }, function (e) { return {href: href, ok: false, status: String(e)}; });
    });
    var input = document.getElementById('trial-table-filter');
    var table = document.getElementById('trial-table');
    var visible = function () {
      return Array.prototype.filter.call(table.tBodies[0].rows, function (r) { return !r.hidden; });
    };
    var cellTexts = function (r) {
      return Array.prototype.map.call(r.cells, function (c) { return c.textContent; });
    };
    var summary = document.querySelector('table.summary');
    out.summary = summary ? Array.prototype.map.call(summary.tBodies[0].rows, cellTexts) : null;
    var first = Array.prototype.filter.call(document.querySelectorAll('p'), function (p) {
      return p.textContent.indexOf('Open first: ') === 0;
    })[0];
    out.open_first = first ? Array.prototype.map.call(first.querySelectorAll('a'), function (a) {
      return [a.textContent, a.getAttribute('href')];
    }) : [];
    out.flagged = Array.prototype.filter.call(table.tBodies[0].rows, function (r) {
      return r.cells[9].textContent.indexOf('open first: ') >= 0;
    }).map(function (r) {
      var a = r.cells[0].querySelector('a');
      return [r.cells[0].textContent, a ? a.getAttribute('href') : null];
    });
    out.filter.before = visible().length;
    input.value = '__WORDS__';
    input.dispatchEvent(new Event('input'));
    out.filter.after = visible().map(function (r) { return r.cells[0].textContent; });
    out.filter.count = document.getElementById('trial-table-count').value;
    input.value = '';
    input.dispatchEvent(new Event('input'));
    var head = table.tHead.rows[0].cells[7];  // completion
    head.click();
    out.sort.ascending = visible().map(function (r) { return r.cells[7].getAttribute('data-k'); });
    head.click();
    out.sort.descending = visible().map(function (r) { return r.cells[7].getAttribute('data-k'); });
    Promise.all(checks).then(function (links) {
      out.links = links;
      var pre = document.createElement('pre');
      pre.id = 'probe-result';
      pre.textContent = JSON.stringify(out);
      document.body.appendChild(pre);
    });
  });
})();
</script>
"""

FLAGS = [
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
    "--no-first-run",
]


def _chromium() -> str | None:
    for name in (os.environ.get("PRESHAPE_CHROMIUM", ""), "chromium", "chromium-browser"):
        if name and (found := shutil.which(name)):
            return found
    return None


class _Quiet(SimpleHTTPRequestHandler):
    def log_message(self, format: str, *args: object) -> None:
        pass


@pytest.fixture(scope="module")
def served(
    tmp_path_factory: pytest.TempPathFactory, synthetic_report: Path
) -> Iterator[tuple[Path, str]]:
    if _chromium() is None:
        pytest.skip("chromium not found (install Debian's chromium, or set PRESHAPE_CHROMIUM)")
    # a copy: the probe page is written into the folder served
    report = copy_report(synthetic_report, tmp_path_factory.mktemp("browser") / "study")
    handler = functools.partial(_Quiet, directory=str(report))
    server = ThreadingHTTPServer(("127.0.0.1", 0), handler)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        yield report, f"http://127.0.0.1:{server.server_address[1]}"
    finally:
        server.shutdown()
        server.server_close()


def _probe(report: Path, base: str, words: str, tmp_path: Path) -> dict[str, object]:
    page = (report / "report.html").read_text(encoding="utf-8")
    probe = PROBE.replace("__WORDS__", words)
    (report / "_probe.html").write_text(
        page.replace("</style></head>", "</style>" + probe + "</head>", 1)
    )
    chromium = _chromium()
    assert chromium is not None
    argv = [chromium, *FLAGS, f"--user-data-dir={tmp_path / 'profile'}",
            "--virtual-time-budget=20000", "--dump-dom", f"{base}/_probe.html"]  # fmt: skip
    done = subprocess.run(argv, capture_output=True, text=True, timeout=180, check=False)
    m = re.search(r'<pre id="probe-result">(.*?)</pre>', done.stdout, re.S)
    assert m, f"no probe result (chromium exit {done.returncode}): {done.stderr[-2000:]}"
    text = m.group(1).replace("&quot;", '"').replace("&lt;", "<").replace("&gt;", ">")
    return dict(json.loads(text.replace("&amp;", "&")))


def test_report_renders_links_resolve_and_trials_filter(
    served: tuple[Path, str], tmp_path: Path
) -> None:
    report, base = served
    comp = pd.read_csv(report / "tables" / "completion_times.csv", dtype={"trial_id": str})
    det = pd.read_csv(report / "tables" / "detection.csv", dtype={"trial_id": str})
    subject = str(sorted(comp["subject"].astype(str))[0])
    expected = sorted(
        comp.loc[
            (comp["subject"].astype(str) == subject) & (comp["mode"] == "assisted"), "trial_id"
        ]
    )
    out = _probe(report, base, f"{subject} assisted", tmp_path)

    assert out["errors"] == []
    images = out["images"]
    assert isinstance(images, list)
    assert len(images) >= 8
    assert all(i["ok"] for i in images), [i for i in images if not i["ok"]]
    links = out["links"]
    assert isinstance(links, list)
    hrefs = {x["href"] for x in links}
    bad = [x for x in links if not x["ok"]]
    assert not bad, bad
    # every figure's PDF and the CSV behind it, every table, and some trial figures are linked
    assert "figures/forest_savings.pdf" in hrefs
    assert "figures/forest_savings.csv" in hrefs
    assert {"tables/completion_times.csv", "tables/detection.csv", "stats.json"} <= hrefs
    assert any(h.startswith("figures/trials/") for h in hrefs)

    flt = out["filter"]
    assert isinstance(flt, dict)
    assert flt["before"] == len(comp) + len(det)
    assert sorted(flt["after"]) == expected  # words match at word starts: not "unassisted"
    assert flt["count"] == f"{len(expected)} of {len(comp) + len(det)} rows shown"

    srt = out["sort"]
    assert isinstance(srt, dict)
    asc = [float(k) for k in srt["ascending"] if k]
    assert asc == sorted(asc)
    assert len(asc) == len(comp) + len(det)
    desc = [float(k) for k in srt["descending"] if k]
    assert desc == sorted(desc, reverse=True)


def test_the_summary_rows_are_one_estimator_and_the_influential_trial_is_linked(
    served: tuple[Path, str], tmp_path: Path
) -> None:
    """Issue 28: the summary table as the browser shows it: each row's saving, interval and p
    are the mixed model's (the paper's mean of ratios in its own column, without a p); the
    most influential trial is flagged in the trial table and linked from the summary to its
    page, which the browser fetched (every link resolves)."""
    report, base = served
    stats = json.loads((report / "stats.json").read_text())
    out = _probe(report, base, "", tmp_path)
    mm = stats["completion"]["primary"]["mixed_model"]
    rows = out["summary"]
    assert isinstance(rows, list)
    tasks = [*stats["study"]["tasks"], "overall"]
    assert len(rows) == len(tasks)
    for task, row in zip(tasks, rows, strict=True):
        m = mm["overall"] if task == "overall" else mm["tasks"][task]
        lo, hi = 100 * m["saving_ci_low"], 100 * m["saving_ci_high"]
        assert row[2] == f"{100 * m['saving']:.1f} % [{lo:.1f}, {hi:.1f}]", task
        assert row[3].endswith(fmt_p(m["p"])), task
        assert "p" not in row[-1].replace("%", ""), task  # no p borrowed for the paper's estimand
    influential = [
        h["trial_id"] for h in stats["highlighted_trials"] if any("most influential" in w
                                                                  for w in h["why"])
    ]  # fmt: skip
    assert influential
    linked = dict(map(tuple, out["open_first"]))
    flagged = dict(map(tuple, out["flagged"]))
    for tid in influential:
        href = f"figures/trials/{trial_figure_name(tid).removesuffix('.png')}.html"
        assert linked[tid] == href
        assert flagged[tid] == href
        page = (report / href).read_text(encoding="utf-8")
        assert "data:image/png;base64," in page
        assert "Flagged: most influential" in page
    ok = {x["href"]: x["ok"] for x in out["links"]}
    assert all(ok[h] for h in linked.values())
