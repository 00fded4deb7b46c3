import re
import tomllib

from runtime.config import validate
from runtime.config_doc import render
from runtime.nodes.settings import Deployment
from runtime.tracker_config import TrackerConfig


def test_config_reference_is_current(repo):
    doc = (repo / "docs" / "config.md").read_text()
    assert doc == render(), "docs/config.md is stale: run `ugv config doc > docs/config.md`"


def test_readme_quick_start_is_two_make_targets(repo):
    readme = (repo / "README.md").read_text()
    block = readme.split("## Quick start", 1)[1].split("```")[1]
    commands = [line.split("#")[0].strip() for line in block.strip().splitlines()]
    assert commands == ["make demo", "make test"]
    makefile = (repo / "Makefile").read_text()
    assert "\ndemo:" in makefile and "\ntest:" in makefile
    assert "make test" in (repo / ".ci" / "run").read_text()


def test_config_snippets_in_the_docs_load(repo):
    # A reader pastes these into a deployment or tracker file; the loader is strict and forbids
    # unknown keys, so a snippet with a section one level off (or a misspelt one) would be
    # rejected on the vehicle, not here, unless checked the loader's way.
    checked = []
    for doc in [*sorted((repo / "docs").glob("*.md")), repo / "README.md"]:
        for block in re.findall(r"```toml\n(.*?)```", doc.read_text(), re.S):
            data = tomllib.loads(block)
            model = Deployment if set(data) <= set(Deployment.model_fields) else TrackerConfig
            validate(model, data, f"{doc.name}: a toml snippet")  # ConfigError naming the doc
            checked.append(doc.name)
    assert checked.count("can.md") >= 2
