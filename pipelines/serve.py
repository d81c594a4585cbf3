"""`umat-al serve`: a read-mostly web view and HTTP API of a catalog, for a lab to run beside its
cron jobs on the same catalog.

`create_app(lab, token=None)` builds the FastAPI app over one open `pipelines.api.Lab`; every
request reads through the Lab's methods, each one short transaction, so the server holds no state
of its own and shows what the cron jobs last wrote.  What it serves:

- pages (server-rendered from `pipelines/templates/serve_*.html`, with the round report's CSS;
  nothing is loaded from outside the app): `/` the campaigns, `/campaigns/{name}` its rounds
  and the live state of a round in training, `/campaigns/{name}/worklist` what to measure next
  (and `worklist.csv`, the columns of `umat-al next --format csv`), `/materials/{code}` one
  material's record; the rounds' own `report.html` / `report.json` and the picks' thumbnails,
  served from the runs folder;
- the JSON API under `/api/`: each route the `as_dict()` / dict the Python API returns, i.e.
  the commands' `--json`; the OpenAPI schema at `/api/openapi.json`;
- one write, `POST /api/materials/{code}/skip`, only where the server was given a token, and only
  with it (`Authorization: Bearer TOKEN`): without a configured token every write is 403
  "read-only server"; a missing or wrong token is 401 and changes nothing.

Every path parameter is held to the CLI's name rules (`catalog.names`), and a file is served only
where its real path (symbolic links followed) lies inside the catalog's runs folder (`served_file`).
Errors are the API's own messages: `{"error": "..."}` under `/api/`, a plain HTML page elsewhere,
never a traceback.  The pages send a Content-Security-Policy that allows nothing from elsewhere.
"""

from __future__ import annotations

import hmac
import json
from pathlib import Path
from typing import Any, Optional

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import HTMLResponse, JSONResponse, Response
from pydantic import BaseModel, ValidationError
from starlette.concurrency import run_in_threadpool
from starlette.exceptions import HTTPException

from catalog.db import shown
from catalog.errors import (BadName, CatalogError, CatalogLocked, CatalogReadOnly, CatalogUnavailable,
                            CatalogWriteFailed, StoreWriteFailed, UnknownMaterial)
from catalog.names import check_campaign_name, check_code
from pipelines.api import Lab, RoundRecord
from pipelines.campaigns import UnknownCampaign
from pipelines.formatting import fmt, json_safe, render_template
from pipelines.progress import lease_live, progress_line
from pipelines.rounds import worklist_csv
from pipelines.workspace import REPORT_HTML, REPORT_JSON, round_dir, thumb_path
from umat_al import __version__
from umat_al.errors import UmatError
from umat_al.maps import MAPS
from umat_al.train import duration_text

#: What the pages may load: their own inline styles, images from the app and the reports' data: URIs.
CONTENT_SECURITY_POLICY = ("default-src 'none'; img-src 'self' data:; style-src 'unsafe-inline'; "
                           "base-uri 'none'; form-action 'none'; frame-ancestors 'none'")

READ_ONLY = "read-only server: start `umat-al serve` with --token (or UMAT_AL_SERVE_TOKEN) to allow writes"


class SkipRequest(BaseModel):
    """The body of `POST /api/materials/{code}/skip`: why the swatch cannot be measured, and the
    campaign (None: the only one), as `umat-al skip CODE --reason REASON --campaign NAME` takes them."""

    reason: str
    campaign: Optional[str] = None


# --- errors --------------------------------------------------------------------------------------

def http_status(error: Exception) -> int:
    """The HTTP status of an API error: 404 for an unknown campaign or material, 400 for a name
    outside the rules and other bad input, 503 where the catalog cannot be read or written now,
    409 for a write the catalog's state refuses."""
    if isinstance(error, (UnknownCampaign, UnknownMaterial)):
        return 404
    if isinstance(error, (CatalogLocked, CatalogUnavailable, CatalogReadOnly, CatalogWriteFailed,
                          StoreWriteFailed)):
        return 503
    if isinstance(error, BadName) or not isinstance(error, CatalogError):
        return 400
    return 409


class Refused(Exception):
    """A request the server answers with `status` and the one line `message`."""

    def __init__(self, status: int, message: str, headers: dict[str, str] | None = None) -> None:
        super().__init__(message)
        self.status, self.headers = status, headers


_TITLES = {400: "bad request", 401: "unauthorised", 403: "forbidden", 404: "not found", 405: "method not allowed",
           409: "conflict", 500: "internal error", 503: "unavailable"}


def _is_api(request: Request) -> bool:
    """Whether the request is for the JSON API (its errors are JSON), below the app's root."""
    path, root = request.scope.get("path", ""), request.scope.get("root_path", "")
    path = path[len(root):] if root and path.startswith(root) else path
    return path == "/api" or path.startswith("/api/")


def error_response(request: Request, status: int, message: str, headers: dict[str, str] | None = None) -> Response:
    """`{"error": message}` under /api/, an HTML page with the message elsewhere."""
    if _is_api(request):
        return JSONResponse({"error": message}, status_code=status, headers=headers)
    html = render_template("serve_error.html", status=status, title=_TITLES.get(status, "error"), message=message,
                           **_page_context(request))
    return HTMLResponse(html, status_code=status, headers=headers)


def _add_error_handlers(app: FastAPI) -> None:
    """The API's errors, refusals, unknown routes and bad parameters, as `error_response`s."""

    async def library_error(request: Request, error: Exception) -> Response:
        return error_response(request, http_status(error), str(error))

    async def refused(request: Request, error: Refused) -> Response:
        return error_response(request, error.status, str(error), error.headers)

    async def http_error(request: Request, error: HTTPException) -> Response:
        message = error.detail if error.status_code != 404 else f"nothing at {request.url.path}"
        return error_response(request, error.status_code, str(message), getattr(error, "headers", None))

    async def bad_parameters(request: Request, error: RequestValidationError) -> Response:
        return error_response(request, 400, _validation_text(error.errors()))

    async def unexpected(request: Request, error: Exception) -> Response:
        # The traceback goes to the server's log (uvicorn's), never to the client.
        return error_response(request, 500, f"internal error ({type(error).__name__}); the server's log says more")

    app.add_exception_handler(Exception, unexpected)
    app.add_exception_handler(UmatError, library_error)
    app.add_exception_handler(CatalogError, library_error)
    app.add_exception_handler(Refused, refused)
    app.add_exception_handler(HTTPException, http_error)
    app.add_exception_handler(RequestValidationError, bad_parameters)


def _validation_text(errors) -> str:
    """Pydantic's errors in one line: 'query k: Input should be a valid integer'."""
    parts = []
    for e in errors:
        where = " ".join(str(p) for p in e.get("loc", ()) if p != "body") or "body"
        parts.append(f"{where}: {e.get('msg', 'invalid')}")
    return "; ".join(parts) or "invalid request"


# --- files ---------------------------------------------------------------------------------------

def served_file(path: Path, root: Path) -> Path | None:
    """The real file `path` stands for, where it is a regular file inside `root`; None otherwise.

    Symbolic links are followed before the check, so a link inside the runs folder that points
    out of it is refused like a `..` would be."""
    try:
        real, top = path.resolve(strict=True), root.resolve(strict=True)
    except (OSError, RuntimeError):
        return None
    return real if real.is_relative_to(top) and real.is_file() else None


def file_response(path: Path, root: Path, media_type: str, missing: str) -> Response:
    """The bytes of `path` (checked by `served_file`), or a 404 saying `missing`."""
    real = served_file(path, root)
    if real is None:
        raise Refused(404, missing)
    try:
        data = real.read_bytes()
    except OSError:
        raise Refused(404, missing) from None
    return Response(data, media_type=media_type)


# --- what the pages show -------------------------------------------------------------------------

def skill_class(value: Any) -> str:
    """The CSS class of a skill: better above 0 (the model beats the trivial predictor), worse below."""
    if not _real(value):
        return ""
    return "better" if value > 0 else "worse"


def verdict(stopped: dict[str, Any] | None, rule: str) -> str:
    """The stopping rule's verdict in words, as `campaign list` and `round status` say it."""
    if stopped:
        return f"stopped by its rule at round {stopped['round']} ({fmt(stopped['budget'])}%): {stopped['why']}"
    return f"stopping rule: {rule}" if rule else "no stopping rule"


def training_view(status: dict[str, Any]) -> dict[str, Any] | None:
    """The trainer's progress of a round in training, as the campaign page shows it: the line of
    `round status`, step of steps, the ETA and the best validation L_BRDF so far; None otherwise."""
    record = status.get("training_progress")
    if not record:
        return None
    running = lease_live(status["lease"])
    eta = record.get("eta_s")
    return {"line": progress_line(record, running=running), "step": record["step"], "steps": record["steps"],
            "eta": duration_text(eta) if running and isinstance(eta, (int, float)) else "—",
            "best": record.get("best_val_l_brdf"), "updated_at": record.get("updated_at")}


def budget_chart(rounds: list[RoundRecord], budgets: list[float], width: int = 560,
                 height: int = 220) -> dict[str, Any] | None:
    """Coordinates of the inline SVG of test L_BRDF against budget, beside the trivial predictor's,
    both axes from 0 (the budget axis to the schedule's last budget, so the chart also says how far
    the campaign is); None where no round is evaluated."""
    done = [r for r in rounds if _real(r.test.get("l_brdf"))]
    if not done:
        return None
    left, right, top, bottom = 52, width - 16, 12, height - 28
    values = [r.test["l_brdf"] for r in done] + [r.test["trivial_l_brdf"] for r in done
                                                  if _real(r.test.get("trivial_l_brdf"))]
    y_max = max(max(values) * 1.1, 1e-9)
    x_max = max([*budgets, *(r.budget for r in done), 1e-9])

    def x(budget: float) -> float:
        return round(left + (right - left) * budget / x_max, 1)

    def y(value: float) -> float:
        return round(bottom - (bottom - top) * value / y_max, 1)

    def point(r: RoundRecord, key: str) -> dict[str, Any]:
        return {"x": x(r.budget), "y": y(r.test[key]), "index": r.index, "value": r.test[key]}

    points = [point(r, "l_brdf") for r in done]
    trivial = [point(r, "trivial_l_brdf") for r in done if _real(r.test.get("trivial_l_brdf"))]
    return {"width": width, "height": height, "left": left, "right": right, "top": top, "bottom": bottom,
            "model": " ".join(f"{p['x']},{p['y']}" for p in points), "points": points,
            "trivial": " ".join(f"{p['x']},{p['y']}" for p in trivial), "trivial_points": trivial,
            "yticks": [{"y": y(v), "label": fmt(v, 2)} for v in (0.0, y_max / 2, y_max)],
            "xticks": [{"x": x(b), "label": fmt(b)} for b in sorted({0.0, *budgets, *(r.budget for r in done)})]}


def _real(value: Any) -> bool:
    """Whether `value` is a finite number a chart can place."""
    return isinstance(value, (int, float)) and not isinstance(value, bool) and value == value \
        and value not in (float("inf"), float("-inf"))


def _page_context(request: Request) -> dict[str, Any]:
    """What every page's template reads: the app's root (links stay inside the app), the version,
    whether writes are allowed, and the helpers of the tables."""
    return {"base": request.scope.get("root_path", "").rstrip("/"), "version": __version__,
            "read_only": getattr(request.app.state, "token", None) is None,
            "skill_class": skill_class, "verdict": verdict}


def page(request: Request, template: str, **context: Any) -> HTMLResponse:
    return HTMLResponse(render_template(template, **_page_context(request), **context))


def json_response(data: Any) -> JSONResponse:
    """`data` as strict JSON (a non-finite number becomes null, as the reports' JSON has it)."""
    return JSONResponse(json_safe(data))


# --- the token -----------------------------------------------------------------------------------

def check_token(request: Request, token: str | None) -> None:
    """Let a write through only with the server's token: Refused 403 where the server has none
    (read-only), 401 where the request's `Authorization: Bearer …` is missing or another."""
    if token is None:
        raise Refused(403, READ_ONLY)
    scheme, _, given = request.headers.get("authorization", "").partition(" ")
    if scheme.lower() != "bearer" or not hmac.compare_digest(given.strip().encode(), token.encode()):
        raise Refused(401, "a write needs the server's token: send the header `Authorization: Bearer TOKEN`",
                      headers={"WWW-Authenticate": "Bearer"})


async def skip_body(request: Request) -> SkipRequest:
    """The skip's JSON body, checked (Refused 400 saying what is wrong)."""
    try:
        data = json.loads(await request.body() or b"null")
        return SkipRequest.model_validate(data)
    except ValueError as e:
        errors = e.errors() if isinstance(e, ValidationError) else [{"loc": ("body",), "msg": "not JSON"}]
        raise Refused(400, f"give a JSON object {{\"reason\": ..., \"campaign\": ...}}: {_validation_text(errors)}") \
            from None


# --- the app -------------------------------------------------------------------------------------

def create_app(lab: Lab, *, token: str | None = None) -> FastAPI:
    """The web app over `lab` (opened by the caller, closed by it); `token` allows writes with it."""
    if token is not None and not token.strip():
        raise UmatError("the server's token is empty; give a real one, or none for a read-only server")
    app = FastAPI(title="UMat-AL", version=__version__, description="A catalog's campaigns, rounds, worklists "
                  "and materials, as the CLI's --json gives them.", openapi_url="/api/openapi.json", docs_url=None,
                  redoc_url=None)
    app.state.lab, app.state.token = lab, token
    _add_error_handlers(app)

    @app.middleware("http")
    async def no_outside_loads(request: Request, call_next):
        response = await call_next(request)
        response.headers.setdefault("Content-Security-Policy", CONTENT_SECURITY_POLICY)
        response.headers.setdefault("X-Content-Type-Options", "nosniff")
        response.headers.setdefault("Referrer-Policy", "no-referrer")
        return response

    _add_pages(app, lab)
    _add_files(app, lab)
    _add_api(app, lab, token)
    return app


def _campaign(lab: Lab, name: str):
    """The campaign `name` (its CampaignInfo), the name checked by the CLI's rule first."""
    return lab.campaign(check_campaign_name(name))


def _add_pages(app: FastAPI, lab: Lab) -> None:
    @app.get("/", response_class=HTMLResponse, include_in_schema=False)
    def index(request: Request):
        return page(request, "serve_index.html", campaigns=lab.campaigns(), catalog=shown(lab.catalog.url))

    @app.get("/campaigns/{name}", response_class=HTMLResponse, include_in_schema=False)
    def campaign_page(request: Request, name: str):
        info = _campaign(lab, name)
        rounds, st = lab.rounds(info.name), lab.status(info.name)
        reports = {r.index: served_file(round_dir(lab.catalog, info.name, r.index) / REPORT_HTML,
                                        lab.catalog.runs) is not None for r in rounds}
        return page(request, "serve_campaign.html", c=info, rounds=rounds, st=st, progress=training_view(st),
                    reports=reports, chart=budget_chart(rounds, info.budgets))

    @app.get("/campaigns/{name}/worklist", response_class=HTMLResponse, include_in_schema=False)
    def worklist_page(request: Request, name: str):
        info = _campaign(lab, name)
        return page(request, "serve_worklist.html", name=info.name, items=lab.worklist(info.name), state=info.state)

    @app.get("/campaigns/{name}/worklist.csv", include_in_schema=False)
    def worklist_file(name: str):
        info = _campaign(lab, name)
        return Response(worklist_csv(lab.worklist(info.name)), media_type="text/csv; charset=utf-8",
                        headers={"Content-Disposition": f'attachment; filename="{info.name}-worklist.csv"'})

    @app.get("/materials/{code}", response_class=HTMLResponse, include_in_schema=False)
    def material_page(request: Request, code: str):
        info = lab.material(check_code(code))
        base = _page_context(request)["base"]
        thumbs = [{"campaign": r.campaign, "round": r.round,
                   "url": f"{base}/thumbs/{r.campaign}/{r.round}/{info.code}.png"} for r in info.rounds
                  if served_file(thumb_path(lab.catalog, r.campaign, r.round, info.code), lab.catalog.runs)]
        return page(request, "serve_material.html", m=info, thumbs=thumbs, map_names=[m.name for m in MAPS])


def _add_files(app: FastAPI, lab: Lab) -> None:
    """The files of the runs folder the pages link to, each built from checked names only."""

    @app.get("/campaigns/{name}/rounds/{index:int}/report.html", include_in_schema=False)
    def report_page(name: str, index: int):
        info = _campaign(lab, name)
        return file_response(round_dir(lab.catalog, info.name, index) / REPORT_HTML, lab.catalog.runs,
                             "text/html; charset=utf-8", f"round {index} of campaign {info.name} has no report (yet)")

    @app.get("/campaigns/{name}/rounds/{index:int}/report.json", include_in_schema=False)
    def report_data(name: str, index: int):
        info = _campaign(lab, name)
        return file_response(round_dir(lab.catalog, info.name, index) / REPORT_JSON, lab.catalog.runs,
                             "application/json", f"round {index} of campaign {info.name} has no report (yet)")

    @app.get("/thumbs/{name}/{index:int}/{filename}", include_in_schema=False)
    def thumbnail(name: str, index: int, filename: str):
        if not filename.endswith(".png"):
            raise Refused(404, f"no thumbnail {filename!r}: thumbnails are CODE.png")
        code = check_code(filename.removesuffix(".png"))
        path = thumb_path(lab.catalog, check_campaign_name(name), index, code)
        return file_response(path, lab.catalog.runs, "image/png",
                             f"no thumbnail of {code} in round {index} of campaign {name}")


def _add_api(app: FastAPI, lab: Lab, token: str | None) -> None:
    """The JSON routes: each the Python API's `as_dict()` / dict, the CLI's `--json`."""

    @app.get("/api/campaigns", summary="Every campaign (`umat-al campaign list --json`)")
    def api_campaigns():
        return json_response([c.as_dict() for c in lab.campaigns()])

    @app.get("/api/campaigns/{name}", summary="One campaign (an element of `umat-al campaign list --json`)")
    def api_campaign(name: str):
        return json_response(_campaign(lab, name).as_dict())

    @app.get("/api/campaigns/{name}/rounds", summary="The campaign's rounds as recorded (Lab.rounds)")
    def api_rounds(name: str):
        return json_response([r.as_dict() for r in lab.rounds(check_campaign_name(name))])

    @app.get("/api/campaigns/{name}/status", summary="Where the campaign stands (`umat-al round status --json`)")
    def api_status(name: str):
        return json_response(lab.status(check_campaign_name(name)))

    @app.get("/api/campaigns/{name}/worklist", summary="What to measure next (`umat-al next --format json`)")
    def api_worklist(name: str, k: Optional[int] = None):
        return json_response([i.as_dict() for i in lab.worklist(check_campaign_name(name), k=k)])

    @app.get("/api/materials/{code}", summary="One material's whole record (Lab.material)")
    def api_material(code: str):
        return json_response(lab.material(check_code(code)).as_dict())

    body_schema = {"requestBody": {"required": True, "content": {"application/json": {
        "schema": SkipRequest.model_json_schema()}}}}

    @app.post("/api/materials/{code}/skip", openapi_extra=body_schema,
              summary="Mark a requested swatch as not measurable (`umat-al skip CODE --reason …`); needs the token")
    async def api_skip(request: Request, code: str):
        check_token(request, token)
        body = await skip_body(request)
        check_code(code)
        if body.campaign is not None:
            check_campaign_name(body.campaign)
        await run_in_threadpool(lab.material, code)  # an unknown code: 404, with the API's message
        name = await run_in_threadpool(lambda: lab.skip(code, body.reason, campaign=body.campaign))
        return json_response({"campaign": name, "code": code, "status": "skipped", "reason": body.reason.strip()})
