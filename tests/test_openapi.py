"""/openapi.json (the /docs page) lists what the endpoints answer (docs/service.md's table)."""
from service.app import create_app


def test_the_preview_documents_its_413_for_too_many_pixels():
    # docs/service.md gives 413 too_many_pixels over TREECORE_MAX_PREVIEW_PIXELS; /docs did not
    responses = create_app().openapi()["paths"]["/jobs/{job_id}/preview"]["get"]["responses"]
    assert "413" in responses
    assert responses["413"]["content"]["application/json"]["schema"] == {
        "$ref": "#/components/schemas/ErrorResponse"}


def test_head_is_not_documented_as_operations_of_its_own():
    # every GET path answers HEAD (service.head.HeadAsGet): /docs would list each one twice
    spec = create_app().openapi()
    assert "/jobs/{job_id}/glb" in spec["paths"]
    assert not [path for path, operations in spec["paths"].items() if "head" in operations]
