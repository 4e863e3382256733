"""The sweep's ``safety_filter`` key: offline runs the pure law and live the controller's layer
unless the spec says otherwise; a wrong value names the key."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.sweep.build import make_tasks
from services.sweep.spec import SpecError, read_spec

SHORT = Path(__file__).resolve().parents[3] / "scenarios" / "short_mission.toml"


def spec(tmp_path: Path, extra: str) -> Path:
    path = tmp_path / "spec.toml"
    path.write_text(f'[sweep]\nscenario = "{SHORT}"\nseeds = 2\n{extra}\n[grid]\n"noise.xi" = [0.0, 0.5]\n')
    return path


@pytest.mark.parametrize("extra, expected", [
    ('mode = "offline"', False), ('mode = "live"', True),
    ('mode = "offline"\nsafety_filter = true', True), ('mode = "live"\nsafety_filter = false', False),
])
def test_each_run_has_the_layer_as_asked_or_as_its_mode_defaults(tmp_path, extra, expected):
    tasks = make_tasks(read_spec(spec(tmp_path, extra)))
    assert len(tasks) == 4 and {t.safety_filter for t in tasks} == {expected}


def test_a_wrong_value_names_the_key(tmp_path):
    with pytest.raises(SpecError, match="sweep.safety_filter.*must be true or false"):
        read_spec(spec(tmp_path, 'safety_filter = "yes"'))
