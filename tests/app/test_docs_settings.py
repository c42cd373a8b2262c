"""Every service setting is documented in docs/service.md's settings table, with its default."""

from __future__ import annotations

import re

from app_testlib import REPO

from app.settings import Settings


def _table_rows() -> dict[str, str]:
    text = (REPO / "docs" / "service.md").read_text()
    section = text.split("## Settings", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        m = re.match(r"^\| `([A-Z_]+)`[^|]*\| `?([^`|]*?)`? \|", line)
        if m:
            rows[m.group(1)] = m.group(2)
    return rows


def test_every_setting_is_in_the_table_with_its_default() -> None:
    rows = _table_rows()
    for name, field in Settings.model_fields.items():
        alias = field.validation_alias
        # the environment variable: SSP_<NAME>, or the first alias choice where there is one
        var = alias.choices[0] if alias is not None else f"SSP_{name.upper()}"
        if alias is not None and not var.isupper():
            var = f"SSP_{name.upper()}"
        assert var in rows, f"{var} missing from docs/service.md's settings table"
        default = field.default
        want = ("unset" if default is None else "(empty)" if default == "" else
                str(default).lower() if isinstance(default, bool) else str(default))
        assert rows[var] == want, (var, rows[var], want)
