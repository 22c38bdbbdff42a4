"""The report page on the tiny preset: every section present, every image beside it and loadable."""

import subprocess
import sys
from html.parser import HTMLParser

import pytest
from PIL import Image

from aoc.report import SECTIONS
from tests.conftest import ROOT


class Page(HTMLParser):
    def __init__(self):
        super().__init__()
        self.images, self.sections = [], []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.images.append(a["src"])
        if tag == "section":
            self.sections.append(a["id"])


# the tests that write the shared page run on one test process, one after another
one_writer = pytest.mark.xdist_group("report_page")


@one_writer
def test_report_page_has_every_section_and_its_images(shared):
    runner = shared
    res = subprocess.run(
        [sys.executable, "-m", "aoc.report", "preset=tiny", f"artifacts_dir={runner.artifacts}"],
        cwd=ROOT,
        capture_output=True,
        text=True,
    )
    assert res.returncode == 0, res.stderr[-2000:]
    page_path = runner.artifacts / "foodboxes" / "report" / "index.html"
    assert str(page_path) in res.stdout
    text = page_path.read_text()
    page = Page()
    page.feed(text)
    assert page.sections == [s[0] for s in SECTIONS]
    assert len(page.images) >= 8 and not any(
        src.startswith(("http", "/")) for src in page.images
    )  # no network, relative
    for src in page.images:
        with Image.open(page_path.parent / src) as im:
            im.load()
            assert im.width > 0 and im.height > 0
    assert "not run yet: <code>make sweep" in text and 'src="active_moves.png"' in text  # the sweep alone was not run
    encoder = text[text.index('<section id="encoder">') :].split("</section>")[0]
    assert "<th>mobilenet</th>" in encoder and "reconstructions" not in encoder  # the encoder that ran, named
    assert "AAE" not in text
    assert 'href="foodboxes/report/index.html"' in (runner.artifacts / "index.html").read_text()


@one_writer
def test_a_report_built_while_another_is_half_written_leaves_one_whole_page(shared, monkeypatch):
    """Two builds of one group's page at once (two users, two make targets): a second build runs
    whole while the first is copying its pictures. Both finish, the page that stays has every
    image, and no half-built folder is left beside it."""
    import shutil

    from aoc import report
    from aoc.app import compose

    cfg = compose(preset="tiny", overrides=[f"artifacts_dir={shared.artifacts}"])
    copy, other = shutil.copyfile, []

    def copy_then_let_another_build_run(src, dst):
        if not other:
            other.append(None)
            other[0] = report.build(cfg, "tiny")  # the second build, from start to end, in the middle of the first
        return copy(src, dst)

    monkeypatch.setattr(report.shutil, "copyfile", copy_then_let_another_build_run)
    first = report.build(cfg, "tiny")
    assert other == [first]
    page = Page()
    page.feed(first.read_text())
    assert page.sections == [s[0] for s in SECTIONS] and len(page.images) >= 8
    assert all((first.parent / src).is_file() for src in page.images)
    assert [p.name for p in first.parent.parent.iterdir() if p.name.startswith(".report")] == []


@one_writer
def test_report_opens_in_headless_chromium_with_every_image_loaded(shared, tmp_path):
    import re
    import shutil

    browser = shutil.which("chromium") or shutil.which("chromium-browser")
    if browser is None:
        pytest.skip("chromium is not installed (make test installs Debian's chromium when apt-get can)")
    runner = shared
    subprocess.run(
        [sys.executable, "-m", "aoc.report", "preset=tiny", f"artifacts_dir={runner.artifacts}"],
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    page = tmp_path / "report" / "index.html"  # a copy: the shared page stays whole for the other tests
    shutil.copytree(runner.artifacts / "foodboxes" / "report", page.parent)

    def loaded():
        dom = subprocess.run(
            [
                browser,
                "--headless",
                "--no-sandbox",
                "--disable-gpu",
                "--virtual-time-budget=5000",
                "--dump-dom",
                page.as_uri(),
            ],
            capture_output=True,
            text=True,
            timeout=120,
        ).stdout
        return re.search(r'data-images-loaded="(\d+)/(\d+)"', dom).groups(), re.findall(r'<section id="([^"]+)"', dom)

    (ok, total), sections = loaded()
    assert ok == total and int(total) >= 5 and sections == [s[0] for s in SECTIONS]
    next(page.parent.glob("rank_pairs_*.png")).unlink()  # a broken image is seen as one
    (ok2, total2), _ = loaded()
    assert int(ok2) == int(total2) - 1


def test_results_tables_are_the_metrics_files_of_the_current_config(shared, tmp_path):
    import json
    import math
    import os

    docs = tmp_path / "docs"
    env = dict(os.environ, AOC_RESULTS_DIR=str(docs))
    cmd = [
        sys.executable,
        "-m",
        "aoc.results",
        "preset=tiny",
        f"artifacts_dir={shared.artifacts}",
        "groups=[foodboxes,three_boxes]",
    ]
    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, env=env)
    assert res.returncode == 0, res.stderr[-2000:]
    rows = json.loads((docs / "results.json").read_text())
    assert {r["stage"] for r in rows} == {
        "rank",
        "validate",
        "active",
        "compare",
    }  # three_boxes has no artifacts: no row
    assert {r["group"] for r in rows} == {"foodboxes"}
    rank = next(r for r in rows if r["stage"] == "rank")
    folder = next((shared.artifacts / "foodboxes" / "rank").glob(f"{rank['key']}/metrics.json"))
    gt = json.loads(folder.read_text())["group_mean"]["spearman_gt"]
    assert rank["values"]["spearman_gt"] == gt and rank["encoder"] == "mobilenet" and rank["overrides"] == []
    text = (docs / "results.md").read_text()
    assert (
        f"| `foodboxes` | tiny | (default) | mobilenet | {math.floor(gt * 1000 + 1e-9) / 1000:.3f} |" in text
    )  # cut, not rounded
    active = next(r for r in rows if r["stage"] == "active")
    from aoc import results  # the row's figures are this artifact's (the formulas: the test below)
    from aoc_core.data import metrics

    m = metrics.read("active", shared.artifacts / "foodboxes" / "active" / active["key"])

    gap = active["values"]["offline, 1 move, chosen minus random next view: paper / belief"]
    assert gap == [results._gap_at_one_move(m, n) for n in ("paper", "belief")] and gap[0] is not None
    assert active["values"]["its ceiling"] == results._gap_ceiling(m) is not None
    # a second config adds its own rows and keeps the first's
    res = subprocess.run([*cmd, "rank.normalize=rank"], cwd=ROOT, capture_output=True, text=True, env=env)
    assert res.returncode == 0 and "0 rows measured" in res.stdout  # not computed: nothing is run
    assert json.loads((docs / "results.json").read_text()) == rows


def test_the_gap_over_a_random_next_view_and_its_ceiling_on_known_numbers():
    from types import SimpleNamespace

    from aoc import results

    m = SimpleNamespace(  # the two parts of the active stage's metrics these figures read
        offline=SimpleNamespace(starts=100, policies={"belief": {"nbv": [0.5, 0.9], "random": [0.5, 0.7]}}),
        offline_reachable={"starts": 60, "random": [0.5, 0.75]},
    )
    assert results._gap_at_one_move(m, "belief") == pytest.approx(0.2)
    assert results._gap_at_one_move(m, "paper") is None
    assert results._gap_ceiling(m) == pytest.approx(0.6 * 0.25)  # 60 of 100 starts, a quarter wrong there


def test_renderer_gap_pairs_each_config_with_its_path_traced_twin():
    from aoc import results

    def row(stage, over, **values):
        return {
            "group": "g",
            "stage": stage,
            "preset": "cpu",
            "overrides": over,
            "values": values,
            "source": "abcdef0123",
        }

    rows = [
        row("validate", [], **{"< 0.5": 1.0, "all": 0.75}),
        row("validate", ["record.renderer=mitsuba"], **{"< 0.5": 0.9, "all": 0.7}),
        row("active", ["x=1"], online=0.95),
        row("active", ["x=1", "record.renderer=mitsuba"], online=0.9),
        row("active", ["y=2", "record.renderer=mitsuba"], online=0.5),
    ]  # no rasterised twin: no line
    table = results.renderer_gap(rows)
    lines = table.splitlines()[2:]
    assert lines == [
        "| `g` | cpu | `x=1` | active: online | 0.950 | 0.900 | -0.050 | abcdef0 / abcdef0 |",
        "| `g` | cpu | (default) | validate: < 0.5 | 1.000 | 0.900 | -0.100 | abcdef0 / abcdef0 |",
        "| `g` | cpu | (default) | validate: all | 0.750 | 0.700 | -0.050 | abcdef0 / abcdef0 |",
    ]
    assert results.renderer_gap(rows[:1]) == ""
    start, end = results.BLOCK
    text = f"intro\n{start}\nold table\n{end}\nrest\n"
    assert results.with_block(text, table) == f"intro\n{start}\n{table}\n{end}\nrest\n"
    assert results.with_block("no markers", table) == "no markers"


def test_encoder_table_lists_each_encoders_ranking_without_the_same_pose_start():
    from aoc import results

    def row(group, encoder, over, rho, stage="rank"):
        return {
            "group": group,
            "stage": stage,
            "preset": "cpu",
            "overrides": over,
            "encoder": encoder,
            "source": "abcdef0123",
            "values": {"spearman_gt": rho, "codebook median error (deg)": 7.25},
        }

    rows = [
        row("g", "mobilenet", ["rank.same_pose_start=false"], 0.9),
        row("g", "aae", ["encoder=aae", "rank.same_pose_start=false"], 0.55),
        row("g", "mobilenet", [], 0.95),  # with the same-pose start: not this table's
        row(
            "g", "mobilenet", ["rank.same_pose_start=false", "rank.steps=3"], 0.1
        ),  # another override: not an encoder's row
        row("g", "mobilenet", ["rank.same_pose_start=false"], 0.2, stage="validate"),
    ]
    lines = results.encoder_table(rows).splitlines()
    assert lines[2:] == [
        "| `g` | cpu | aae | 0.550 | - | - | 7.250 | abcdef0 |",
        "| `g` | cpu | mobilenet | 0.900 | - | - | 7.250 | abcdef0 |",
    ]
    assert results.encoder_table(rows[2:]) == ""
    start, end = results.BLOCKS["encoders"]
    text = f"{start}\nold\n{end}\n{results.BLOCK[0]}\ngap\n{results.BLOCK[1]}\n"
    assert (
        results.with_block(text, "new", "encoders")
        == f"{start}\nnew\n{end}\n{results.BLOCK[0]}\ngap\n{results.BLOCK[1]}\n"
    )


def test_configs_that_share_an_artifact_share_its_line():
    """A rank artifact that the default and an active-only override both point to is one line
    naming both configs, not two lines with the same figures."""
    from aoc import results

    def row(over, key, rho):
        return {
            "group": "g",
            "stage": "rank",
            "preset": "cpu",
            "overrides": over,
            "encoder": "mobilenet",
            "key": key,
            "source": "abcdef0",
            "created": "2026-01-01",
            "values": {"spearman_gt": rho},
        }

    text = results.markdown(
        [row([], "k1", 0.9), row(["active.policy=paper"], "k1", 0.9), row(["encoder=aae"], "k2", 0.5)]
    )
    lines = [line for line in text.splitlines() if line.startswith("| `g`")]
    assert len(lines) == 2
    assert lines[0].startswith("| `g` | cpu | (default) / `active.policy=paper` | mobilenet | 0.900 |")
    assert lines[1].startswith("| `g` | cpu | `encoder=aae` | mobilenet | 0.500 |")


def test_the_same_overrides_in_another_order_replace_a_configs_row():
    """``ARGS='a=1 b=2'`` and ``ARGS='b=2 a=1'`` are one config: its row is replaced, not repeated."""
    from aoc import results

    def row(over, rho):
        return {
            "group": "g",
            "stage": "rank",
            "preset": "cpu",
            "overrides": over,
            "encoder": "mobilenet",
            "key": "k",
            "source": "abcdef0",
            "created": "2026-01-01",
            "values": {"spearman_gt": rho},
        }

    merged = results.merge([row(["rank.b=2", "rank.a=1"], 0.1), row([], 0.3)], [row(["rank.a=1", "rank.b=2"], 0.2)])
    assert [(r["overrides"], r["values"]["spearman_gt"]) for r in merged] == [
        ([], 0.3),
        (["rank.a=1", "rank.b=2"], 0.2),
    ]


def test_every_column_a_stage_collects_is_shown_in_exactly_one_of_its_tables():
    from aoc import results

    for stage, shown in results.SHOWN.items():
        collected = [c for c, _ in results.TABLES[stage][1]]
        placed = [c for _, cols in shown for c in cols]
        assert sorted(placed) == sorted(collected), stage
    row = {
        "group": "g",
        "stage": "active",
        "preset": "cpu",
        "overrides": [],
        "encoder": "mobilenet",
        "key": "k",
        "source": "s",
        "created": "2026-01-01",
        "values": {"online": 0.9876, "starts there": 12},
    }
    md = results.markdown([row])
    assert md.count("## active:") == len(results.SHOWN["active"])
    assert "| 0.987 |" in md and "| 12 |" in md  # each figure lands in its own table
