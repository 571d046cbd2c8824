"""/docs: the OpenAPI reference (Swagger UI) from the package's own copy of its assets, so it works offline.

FastAPI's default page loads Swagger UI from a CDN and is blank without internet; the files are vendored,
unchanged, under ``app/web/static/vendor/swagger-ui`` (version and licence in its README). ReDoc is not
offered: it would need its own vendored bundle, and /docs is the one reference the README points to.
"""

from __future__ import annotations

from fastapi import APIRouter, Request
from fastapi.openapi.docs import get_swagger_ui_html
from fastapi.responses import HTMLResponse

router = APIRouter(include_in_schema=False)
ASSETS = "/static/vendor/swagger-ui"


@router.get("/docs")
def swagger_ui(request: Request) -> HTMLResponse:
    root = str(request.scope.get("root_path", "")).rstrip("/")  # behind a proxy that strips a prefix
    return get_swagger_ui_html(
        openapi_url=f"{root}{request.app.openapi_url}",
        title=f"{request.app.title} API",
        swagger_js_url=f"{root}{ASSETS}/swagger-ui-bundle.js",
        swagger_css_url=f"{root}{ASSETS}/swagger-ui.css",
        swagger_favicon_url=f"{root}{ASSETS}/favicon-32x32.png",
        swagger_ui_parameters={"validatorUrl": None},  # no request to swagger.io's online validator
    )
