"""Settings that are choices are ``Literal``s checked when read; a bad value is one line naming it."""

import logging
from typing import get_args

import pytest
from pydantic import ValidationError

import sparseshape
from app.settings import LogFormat, LogLevel, Preset, Settings, SettingsError, get_settings


def test_preset_choices_are_the_cores_presets():
    assert set(get_args(Preset)) == set(sparseshape.PRESETS)


def test_the_vertex_budget_is_off_or_at_least_the_cores_minimum():
    from app.settings import MIN_VERTEX_BUDGET
    from sparseshape.budget import MIN_VERTEX_BUDGET as CORE_MINIMUM

    assert MIN_VERTEX_BUDGET == CORE_MINIMUM
    assert Settings(vertex_budget=0).vertex_budget == 0
    assert Settings(vertex_budget=MIN_VERTEX_BUDGET).vertex_budget == MIN_VERTEX_BUDGET
    for bad in (-5, MIN_VERTEX_BUDGET - 1):
        with pytest.raises(ValidationError, match="SPARSESHAPE_VERTEX_BUDGET"):
            Settings(vertex_budget=bad)


def test_log_choices_are_what_logging_knows():
    assert set(get_args(LogLevel)) <= set(logging.getLevelNamesMapping())
    assert set(get_args(LogFormat)) == {"json", "text"}


def test_log_level_is_accepted_in_any_case():
    assert Settings(log_level="warning").log_level == "WARNING"
    assert Settings(log_level="Debug").log_level == "DEBUG"


@pytest.mark.parametrize(
    ("field", "value"), [("preset", "papr"), ("log_format", "xml"), ("log_level", "loud"), ("log_level", "10")]
)
def test_a_value_outside_the_choices_is_rejected(field, value):
    with pytest.raises(ValidationError, match=field):
        Settings(**{field: value})


@pytest.fixture
def fresh_settings():
    get_settings.cache_clear()
    yield
    get_settings.cache_clear()


def test_environment_typo_is_one_line_with_the_value_and_the_choices(monkeypatch, fresh_settings):
    monkeypatch.setenv("SPARSESHAPE_PRESET", "papr")
    monkeypatch.setenv("SPARSESHAPE_LOG_FORMAT", "xml")
    with pytest.raises(SettingsError) as caught:
        get_settings()
    assert str(caught.value) == (
        "invalid settings: SPARSESHAPE_PRESET='papr' is not allowed (expected 'paper' or 'robust'); "
        "SPARSESHAPE_LOG_FORMAT='xml' is not allowed (expected 'json' or 'text')"
    )


def test_cross_field_check_is_one_line_too(monkeypatch, fresh_settings):
    monkeypatch.setenv("SPARSESHAPE_WORKER_CONCURRENCY", "0")
    with pytest.raises(SettingsError, match="worker_concurrency must be >= 1") as caught:
        get_settings()
    assert "\n" not in str(caught.value)
