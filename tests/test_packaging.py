"""The project as a wheel: a plain (non-editable) install serves the labelling page too."""

import json
import os
import shutil
import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent

SERVE_FROM_WHEEL = """
import json, sys
from fastapi.testclient import TestClient
import app
from app.main import create_app
from app.settings import Settings
settings = Settings.for_run(sys.argv[1], render_clips=False)
with TestClient(create_app(settings), base_url="http://127.0.0.1") as client:
    page, script = client.get("/"), client.get("/static/app.js")
print(json.dumps({"app": app.__file__, "page": page.status_code, "title": "<title>" in page.text,
                  "script": script.status_code}))
"""


def test_a_wheel_carries_the_page_and_serves_it(tmp_path):
    source = tmp_path / "source"  # a copy: building writes build/ and *.egg-info beside the sources
    for name in ("pyproject.toml", "README.md"):
        source.mkdir(exist_ok=True)
        shutil.copy(ROOT / name, source / name)
    for name in ("app", "trainer", "db", "frontend"):
        shutil.copytree(ROOT / name, source / name, ignore=shutil.ignore_patterns("__pycache__"))
    built = subprocess.run([sys.executable, "-m", "pip", "wheel", "-q", "--no-deps", "--no-build-isolation",
                            "-w", str(tmp_path / "wheel"), str(source)], capture_output=True, text=True, timeout=600)
    assert built.returncode == 0, built.stderr
    (wheel,) = (tmp_path / "wheel").glob("dipper-*.whl")
    with zipfile.ZipFile(wheel) as archive:
        names = set(archive.namelist())
        archive.extractall(tmp_path / "site")
    assert {"frontend/index.html", "frontend/app.js", "frontend/style.css", "frontend/admin.html", "frontend/admin.js",
            "app/frontend.py", "db/migrations/env.py", "db/migrations/versions/0001_first_store.py"} <= names
    (tmp_path / "run").mkdir()
    served = subprocess.run([sys.executable, "-c", SERVE_FROM_WHEEL, str(tmp_path / "run")], capture_output=True,
                            text=True, timeout=300, cwd=tmp_path,
                            env={**os.environ, "PYTHONPATH": str(tmp_path / "site")})
    assert served.returncode == 0, served.stderr
    result = json.loads(served.stdout.strip().splitlines()[-1])
    assert Path(result["app"]).is_relative_to(tmp_path / "site")  # the wheel's code, not the checkout's
    assert (result["page"], result["title"], result["script"]) == (200, True, 200)
