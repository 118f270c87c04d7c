"""The README and docs/ hold together: length, links, the generated scene reference, the README's own scene file,
and the package's shape (modules small enough to read at once, no Taichi on `import taichi_splat`)."""
import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [ROOT / "README.md", ROOT / "CHANGELOG.md", *DOCS]
LINK = re.compile(r"\[[^\]]*\]\(([^)\s]+)\)")


def test_readme_is_a_page():
    n = len((ROOT / "README.md").read_text().splitlines())
    assert n <= 220, f"README.md has {n} lines; the reference belongs in docs/"


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_resolve(page):
    broken = []
    for target in LINK.findall(page.read_text()):
        if re.match(r"[a-z]+:", target) or target.startswith("#"):
            continue  # a URL or an anchor in the same page
        path = (page.parent / target.split("#")[0]).resolve()
        if not path.exists():
            broken.append(target)
    assert not broken, f"{page.name}: links to missing files: {broken}"


def test_every_doc_is_linked_from_the_readme():
    readme = (ROOT / "README.md").read_text()
    missing = [p.name for p in DOCS if f"docs/{p.name}" not in readme]
    assert not missing, f"docs not linked from README.md: {missing}"


def test_scene_reference_is_current():
    from taichi_splat.scene_docs import reference_document
    committed = (ROOT / "docs" / "scene-format.md").read_text()
    assert committed == reference_document(), (
        "docs/scene-format.md is stale: run `taichi-splat scenes --reference > docs/scene-format.md`")
    out = subprocess.run([sys.executable, "-m", "taichi_splat.cli", "scenes", "--reference"], cwd=ROOT,
                         capture_output=True, text=True, check=True).stdout
    assert out == committed


def test_scene_reference_example_is_a_valid_scene():
    from taichi_splat.scene import parse_scene
    from taichi_splat.scene_docs import INTRO
    import tomllib
    example = re.search(r"```toml\n(.*?)```", INTRO, re.S).group(1)
    config = parse_scene(tomllib.loads(example), "scene-format example")
    assert config["tools"]["cuts"][0]["duration"] == 0.6 and config["objects"][0]["shape"] == "blob"


def test_readme_scene_file_builds_and_runs(tmp_path):
    """The quickstart's own-mesh scene, with a mesh of that name, loads, builds and steps as written."""
    import numpy as np
    import trimesh
    from taichi_splat import scene
    text = (ROOT / "README.md").read_text()
    toml = re.search(r"```toml\n# liver.toml\n(.*?)```", text, re.S).group(1)
    trimesh.creation.icosphere(subdivisions=3, radius=2.0).export(tmp_path / "liver.obj")
    (tmp_path / "liver.toml").write_text(toml.replace("count = 6000", "count = 600"))
    built = scene.build(scene.load_scene_dict(tmp_path / "liver.toml"), frames=3)
    x0 = built.sim.positions().copy()
    assert np.ptp(x0, axis=0).max() == pytest.approx(1.0, rel=0.05)  # size = 0.5 half extent
    assert x0[:, 1].min() == pytest.approx(0.3, abs=0.02)              # above_ground
    built.sim.step(3)
    assert np.isfinite(built.sim.positions()).all() and built.sim.positions()[:, 1].min() < x0[:, 1].min()


def _modules():
    return sorted((ROOT / "taichi_splat").rglob("*.py"))


def test_modules_and_classes_are_small():
    """Issue #26: no module over about 600 lines, no class over about 300."""
    big = []
    for path in _modules():
        text = path.read_text()
        if text.count("\n") > 620:
            big.append(f"{path.relative_to(ROOT)}: {text.count(chr(10))} lines")
        for node in ast.walk(ast.parse(text)):
            if isinstance(node, ast.ClassDef) and node.end_lineno - node.lineno + 1 > 320:
                big.append(f"{path.relative_to(ROOT)}: class {node.name} {node.end_lineno - node.lineno + 1} lines")
    assert not big, big


def test_import_does_not_start_taichi():
    code = "import sys, taichi_splat; assert 'taichi' not in sys.modules, 'taichi imported'"
    subprocess.run([sys.executable, "-c", code], cwd=ROOT, check=True)
