"""The labelling page's files at / and /static/, and the small endpoints it reads: legend, annotator counts."""

import re

from trainer.legend import GOAL_RGBA, MARKERS, SUBGOAL_RGBA, css_color


def test_index_and_static_files_are_served(client):
    page = client.get("/")
    assert page.status_code == 200 and page.headers["content-type"].startswith("text/html")
    for asset in re.findall(r'(?:src|href)="(/static/[^"]+)"', page.text):
        response = client.get(asset)
        assert response.status_code == 200, asset
    assert client.get("/static/app.js").headers["content-type"].split(";")[0] in ("text/javascript", "application/javascript")
    assert client.get("/static/style.css").headers["content-type"].startswith("text/css")
    missing = client.get("/static/nothing.js")
    assert missing.status_code == 404 and "detail" in missing.json()
    assert client.get("/docs").status_code == 200  # the API's own pages still work
    assert "/api/events" in client.get("/openapi.json").json()["paths"]


def test_page_shows_every_shortcut(client):
    html = client.get("/").text
    for preference, keys in {"left": "ArrowLeft 1", "right": "ArrowRight 2", "equal": "ArrowDown =", "skip": "s"}.items():
        assert f'data-preference="{preference}" aria-keyshortcuts="{keys}"' in html
    assert 'aria-keyshortcuts="r"' in html
    assert 'id="undo" aria-keyshortcuts="u Control+Z"' in html


def test_legend_serves_the_renderers_colours(client):
    legend = client.get("/api/legend").json()
    assert [marker["name"] for marker in legend] == list(MARKERS) == ["goal", "subgoal"]
    by_name = {marker["name"]: marker for marker in legend}
    assert by_name["goal"]["css_color"] == "#ff0000" and by_name["goal"]["rgba"] == list(GOAL_RGBA)
    assert by_name["subgoal"]["css_color"] == css_color(SUBGOAL_RGBA) and by_name["subgoal"]["rgba"] == list(SUBGOAL_RGBA)
    assert all(marker["description"] for marker in legend)


def test_css_color():
    assert css_color((0.0, 0.8, 1.0, 1.0)) == "#00ccff"
    assert css_color((1.0, 0.0, 0.0, 0.5)) == "rgba(255, 0, 0, 0.5)"
    assert css_color((2.0, -1.0, 0.5, 1.0)) == "#ff0080"  # clamped to 0..1


def test_annotator_counts(client, seed, store):
    _, pair_ids = seed(2)
    assert client.get("/api/annotators/stats", params={"annotator": "alice"}).json() == {"annotator": "alice", "labels": 0}
    store.add_label(pair_ids[0], "alice", "left")
    store.add_label(pair_ids[1], "alice", "skip")
    store.add_label(pair_ids[0], "bob", "right")
    assert client.get("/api/annotators/stats", params={"annotator": "alice"}).json()["labels"] == 2
    assert client.get("/api/annotators/stats", params={"annotator": " bob "}).json() == {"annotator": "bob", "labels": 1}
    bad = client.get("/api/annotators/stats", params={"annotator": ""})
    assert bad.status_code == 422 and "annotator" in bad.json()["detail"]
    assert client.get("/api/annotators/stats").status_code == 422
