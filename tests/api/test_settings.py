"""Settings come from DIPPER_* variables, with defaults and messages that name the fix."""

import pytest

from app.settings import Settings, SettingsError


def test_defaults_for_a_run_folder(tmp_path):
    settings = Settings.from_env(tmp_path, environ={})
    assert settings.run_dir == tmp_path
    assert settings.database_url == f"sqlite:///{tmp_path.resolve() / 'dipper.db'}"
    assert settings.lease_seconds == 60 and settings.max_body_bytes == 16 * 1024
    assert settings.clip_dir == tmp_path / "clips"
    assert settings.admin_token_generated and len(settings.admin_token) >= 32
    assert settings.admin_token not in repr(settings)
    assert Settings.from_env(tmp_path, environ={}).admin_token != settings.admin_token


def test_environment_overrides(tmp_path):
    settings = Settings.from_env(environ={
        "DIPPER_RUN_DIR": str(tmp_path), "DIPPER_DATABASE_URL": "sqlite:///elsewhere.db",
        "DIPPER_ADMIN_TOKEN": "secret", "DIPPER_LEASE_SECONDS": "2.5", "DIPPER_MAX_BODY_BYTES": "1000",
        "DIPPER_CLIP_DIR": str(tmp_path / "videos"), "DIPPER_OVERLAP": "0.25",
    })
    assert (settings.run_dir, settings.database_url, settings.admin_token) == (tmp_path, "sqlite:///elsewhere.db", "secret")
    assert not settings.admin_token_generated
    assert (settings.lease_seconds, settings.max_body_bytes, settings.clip_dir) == (2.5, 1000, tmp_path / "videos")
    assert settings.overlap == 0.25 and Settings.from_env(tmp_path, environ={}).overlap == 0.0


@pytest.mark.parametrize("variable, value, message", [
    ("DIPPER_LEASE_SECONDS", "soon", "not a number"),
    ("DIPPER_LEASE_SECONDS", "0", "must be > 0"),
    ("DIPPER_LEASE_SECONDS", "nan", "must be > 0"),
    ("DIPPER_MAX_BODY_BYTES", "1.5", "not an integer"),
    ("DIPPER_MAX_BODY_BYTES", "-1", "positive"),
    ("DIPPER_ADMIN_TOKEN", "", "admin token is empty"),
    ("DIPPER_OVERLAP", "some", "not a number"),
    ("DIPPER_OVERLAP", "1.5", "share of pairs answered twice"),
    ("DIPPER_OVERLAP", "nan", "share of pairs answered twice"),
])
def test_bad_values_name_the_variable(tmp_path, variable, value, message):
    with pytest.raises(SettingsError, match=message):
        Settings.from_env(tmp_path, environ={variable: value})
