"""The template loader: versions, rendering, and that every campaign task has a JSON-explicit template."""

from __future__ import annotations

import pytest

import prompts


@pytest.mark.parametrize("task", prompts.TASKS)
def test_every_task_has_a_versioned_template_that_asks_for_json(task):
    template = prompts.load(task)
    assert template.version == max(prompts.versions(task)) >= 1
    assert "JSON" in template.text and "# system" in template.text and "# user" in template.text


def test_render_fills_placeholders_and_writes_sequences_as_json():
    template = prompts.PromptTemplate(
        "demo", 1, "# system\nBe brief.\n# user\nPick from {options} for {who}."
    )
    messages = template.render({"options": ("deer", "cow, brown"), "who": "h", "unused": 1})
    assert messages == [
        {"role": "system", "content": "Be brief."},
        {"role": "user", "content": 'Pick from ["deer", "cow, brown"] for h.'},
    ]


def test_json_braces_are_not_placeholders_but_missing_variables_are_named():
    template = prompts.PromptTemplate("demo", 1, '# user\n{"concept": "{concept}"} and {other}')
    assert template.placeholders == {"concept", "other"}
    with pytest.raises(ValueError, match=r"lack \['other'\]"):
        template.render({"concept": "tree"})


@pytest.mark.parametrize(
    ("name", "version", "message"),
    [
        ("no_such_task", None, "available"),
        ("source_concepts", 99, r"available versions: \[1\]"),
        ("../secrets", None, "template name"),
        ("source_concepts", "v1", "positive int"),
    ],
)
def test_load_rejects_unknown_names_and_versions(name, version, message):
    with pytest.raises(ValueError, match=message):
        prompts.load(name, version)


def test_target_purposes_describe_the_papers_non_drivable_objects():
    assert "non-drivable" in prompts.target_purposes()["non_drivable"]
