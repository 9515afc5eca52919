"""`mpreg serve`'s request errors: one line on stderr, Datasette's own error page in the browser.

Datasette's built-in `handle_exception` prints a traceback with its locals for every request
error (a missing table, a user's bad SQL) whenever `rich` is installed. `use_one_line_errors`
swaps it for this plugin, which answers with the same status, JSON or HTML page and prints
``mpreg serve: STATUS METHOD PATH: MESSAGE`` instead.
"""

from __future__ import annotations

import sys
from typing import Any

from datasette import Response, hookimpl

NAME = "mpreg.browse_errors"
BUILTIN = "datasette.handle_exception"


def _status(exception: BaseException) -> tuple[int, dict[str, Any], Any, str | None]:
    """Status, extra JSON fields, message and title, as Datasette's default handler has them."""
    from datasette.utils.asgi import Base400
    from datasette.views.base import DatasetteError
    from markupsafe import Markup

    if isinstance(exception, Base400):
        return exception.status, {}, exception.args[0] if exception.args else "", None
    if isinstance(exception, DatasetteError):
        message = Markup(exception.message) if exception.message_is_html else exception.message
        return exception.status, dict(exception.error_dict), message, exception.title
    return 500, {}, str(exception), None


def one_line(status: int, method: str, path: str, message: Any, exception: BaseException) -> str:
    """The stderr line for one failed request (the exception's type where the server failed)."""
    text = " ".join(str(message).split())
    if status >= 500:
        text = f"{type(exception).__name__}: {text}"
    return f"mpreg serve: {status} {method} {path}: {text}"


@hookimpl
def handle_exception(datasette: Any, request: Any, exception: BaseException) -> Any:
    """Datasette's error response, with one line on stderr in place of a traceback."""

    async def inner() -> Any:
        status, info, message, title = _status(exception)
        print(one_line(status, request.method, request.path, message, exception), file=sys.stderr)
        info.update({"ok": False, "error": message, "status": status, "title": title})
        headers: dict[str, str] = {}
        if datasette.cors:
            from datasette.utils import add_cors_headers

            add_cors_headers(headers)
        if request.path.split("?")[0].endswith(".json"):
            return Response.json(info, status=status, headers=headers)
        template = datasette.jinja_env.select_template([f"{status}.html", "error.html"])
        context = dict(
            info, urls=datasette.urls, app_css_hash=datasette.app_css_hash(), menu_links=list
        )
        return Response.html(await template.render_async(context), status=status, headers=headers)

    return inner


def use_one_line_errors() -> None:
    """Put this plugin in place of Datasette's built-in handler (once per process)."""
    from datasette.plugins import pm

    if pm.get_plugin(BUILTIN) is not None:
        pm.unregister(name=BUILTIN)
    if pm.get_plugin(NAME) is None:
        pm.register(sys.modules[__name__], name=NAME)
