"""``sparseshape update``: what it refuses before calling the API (exit 2, one line), and an unreachable service.
The success path runs in the README's CLI block (``tests/e2e/test_readme.py``)."""

from __future__ import annotations

import re

import pytest
from typer.testing import CliRunner

from app.cli import app

runner = CliRunner()


@pytest.mark.parametrize(
    ("args", "words"),
    [
        (["7"], "give --label, --clear-label, --name or --metadata"),
        (["7", "--label", "x", "--clear-label"], "not both"),
        (["7", "--metadata", "{nope"], "not JSON"),
        (["0", "--label", "x"], "greater than or equal to 1"),
    ],
)
def test_update_refuses_bad_arguments_before_calling_the_api(args, words):
    result = runner.invoke(app, ["update", *args, "--api", "http://127.0.0.1:9"])
    assert result.exit_code == 2, result.output
    said = " ".join(re.sub("[│╭╮╰╯─]", " ", result.output).split())  # rich's error box wraps long lines
    assert words in said and "cannot reach" not in said, result.output


def test_update_against_an_unreachable_service_is_one_clear_line():
    result = runner.invoke(app, ["update", "7", "--label", "x", "--api", "http://127.0.0.1:9"])
    assert result.exit_code == 2
    assert "cannot reach the service" in result.stderr
