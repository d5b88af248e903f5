"""hardware.version: the one code identity that checkpoints and sessions record, in either recorded form."""

from __future__ import annotations

import pytest

from hardware.version import CodeVersion, code_version, package_version, sources_sha256


def test_a_session_records_the_package_version_as_a_string():
    cv = code_version()
    assert cv == CodeVersion(package_version()) and cv.to_json() == package_version() == str(cv)
    assert isinstance(cv.to_json(), str) and cv.to_json()


def test_a_checkpoint_records_the_version_and_the_digest_of_its_sources(tmp_path):
    (tmp_path / "a.py").write_text("x = 1\n")
    (tmp_path / "b.py").write_text("y = 2\n")
    cv = code_version(("policy", [tmp_path / "b.py", tmp_path / "a.py"]))
    record = cv.to_json()
    assert record == {"package": package_version(), "policy_sources_sha256": sources_sha256([tmp_path / "a.py", tmp_path / "b.py"])}
    assert len(record["policy_sources_sha256"]) == 16
    (tmp_path / "b.py").write_text("y = 3\n")
    assert code_version(("policy", [tmp_path / "a.py", tmp_path / "b.py"])).to_json() != record


@pytest.mark.parametrize("recorded", [
    "0.1.0", "unknown",  # sessions (store meta, sessions table, exports)
    {"package": "0.1.0", "policy_sources_sha256": "affc4f68b733183a"},  # policy.json / reward.json
])
def test_every_recorded_form_reads_back_unchanged(recorded):
    assert CodeVersion.from_json(recorded).to_json() == recorded


def test_something_else_is_not_a_code_version():
    with pytest.raises(ValueError, match="not a recorded code version"):
        CodeVersion.from_json(3)
