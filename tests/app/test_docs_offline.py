"""/docs and /redoc work without internet: every script and stylesheet they load is served by
the app itself (fastapi-offline's bundle), none comes from another host."""

from __future__ import annotations

import re

import pytest


def _asset_urls(html: str) -> list[str]:
    """Every URL a page loads: script src, link href (css, icons), and the JS bundles' URLs."""
    return re.findall(r"""<script[^>]*\ssrc=["']([^"']+)""", html) + \
        re.findall(r"""<link[^>]*\shref=["']([^"']+)""", html) + \
        re.findall(r"""(?:url|spec-url)\s*[:=]\s*["']([^"']+)""", html)


@pytest.mark.parametrize("page, expected", [
    ("/docs", ("swagger-ui-bundle.js", "swagger-ui.css")),
    ("/redoc", ("redoc.standalone.js",)),
])
def test_docs_pages_load_only_local_assets(client, page: str, expected: tuple[str, ...]
                                           ) -> None:
    r = client.get(page)
    assert r.status_code == 200 and "text/html" in r.headers["content-type"]
    urls = _asset_urls(r.text)
    for name in expected:
        assert any(u.endswith(name) for u in urls), (name, urls)
    assert "/openapi.json" in urls
    for url in urls:
        assert url.startswith("/") and not url.startswith("//"), f"external asset {url}"
        got = client.get(url)
        assert got.status_code == 200, url
        assert len(got.content) > 100, url
    assert "cdn" not in r.text.lower()


def test_swagger_bundle_is_the_real_library(client) -> None:
    js = client.get("/static-offline-docs/swagger-ui-bundle.js")
    assert js.status_code == 200 and len(js.content) > 500_000
    assert "SwaggerUIBundle" in js.text[:2_000_000]


def test_map_png_legend_is_in_the_api_description(client) -> None:
    op = client.get("/openapi.json").json()["paths"]["/v1/scenes/{scene_id}/map.png"]["get"]
    assert "walkable #e6c878" in op["description"] and "+y up" in op["description"]
    assert client.get("/v1/scenes/plaza").json()["map_legend"]["non_drivable"] == "#d23232"
