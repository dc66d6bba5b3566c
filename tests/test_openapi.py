"""/openapi.json (the /docs page) lists what the endpoints answer (docs/service.md's table)."""
from service.app import create_app


def test_the_preview_documents_its_413_for_too_many_pixels():
    # docs/service.md gives 413 too_many_pixels over TREECORE_MAX_PREVIEW_PIXELS; /docs did not
    responses = create_app().openapi()["paths"]["/jobs/{job_id}/preview"]["get"]["responses"]
    assert "413" in responses
    assert responses["413"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/ErrorResponse"}


def test_head_is_answered_on_the_paths_docs_service_md_names_and_no_other():
    # docs/service.md said "HEAD is not answered but on /docs and /openapi.json": /redoc and
    # /docs/oauth2-redirect answer it too
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "service.md").read_text()
    named = set(re.findall(r"`(/[^`]*)`", re.search(r"`HEAD` is answered\s+only on ([^)]*)\)", text)[1]))
    answered = {r.path for r in create_app().router.routes if "HEAD" in (getattr(r, "methods", None) or ())}
    assert answered == named
