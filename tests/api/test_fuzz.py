"""Schemathesis against the app's own /openapi.json: generated requests (valid and not) to every
operation, a bounded number per operation, on a store with pairs in it, with and without personal
tokens. No request may get a 5xx, and every response must match what the schema documents (status
code, content type, headers, body: the 422 body's shape included).

One check of schemathesis' defaults is left out: that every schema-valid request is accepted. An
annotator name is NFKC-normalised and refused when it holds invisible format characters (Unicode
Cf, Co) or is blank after trimming, which a JSON-schema pattern cannot say, so a generated
"valid" name may rightly get 422 (tests/api/test_labels.py checks those refusals one by one)."""

from __future__ import annotations

import pytest

schemathesis = pytest.importorskip("schemathesis")
from hypothesis import HealthCheck, settings  # noqa: E402  (schemathesis brings hypothesis)
from schemathesis.checks import not_a_server_error  # noqa: E402
from schemathesis.specs.openapi.checks import positive_data_acceptance  # noqa: E402

CASES_PER_OPERATION = 25  # about 20 operations: a few hundred requests, a minute or so


@pytest.fixture(params=["none", "tokens"])
def fuzzed_app(request, settings, clock, seed):
    """The app with any name labelling (``--auth none``) and with personal tokens (``--auth tokens``)."""
    import dataclasses

    from app.main import create_app

    seed(3)  # pairs, segments and clips' ids for the generated requests to find (or not)
    return create_app(dataclasses.replace(settings, allowed_hosts=("testserver",), auth=request.param),  # the ASGI client's Host
                      clock=clock)


def test_no_request_gets_a_5xx_and_every_answer_matches_the_schema(fuzzed_app):
    from hypothesis import given

    schema = schemathesis.openapi.from_asgi("/openapi.json", fuzzed_app)
    checked = []
    for result in schema.get_all_operations():
        operation = result.ok()
        if operation.path == "/api/events":  # an endless stream; tests/test_browser.py reads it over real HTTP
            continue

        @given(case=operation.as_strategy())
        @settings(max_examples=CASES_PER_OPERATION, deadline=None, derandomize=True,
                  suppress_health_check=list(HealthCheck), database=None)
        def check(case):
            if case.path.startswith("/api/viewer/pairs/"):  # no 3-D view runs here: its documented 503
                response = case.call_and_validate(excluded_checks=[positive_data_acceptance, not_a_server_error])
                assert response.status_code in (404, 422, 503) and "internal" not in response.text
            else:
                case.call_and_validate(excluded_checks=[positive_data_acceptance])

        check()
        checked.append(operation.label)
    assert len(checked) >= 15, checked  # every operation but the stream was fuzzed
    assert fuzzed_app.state.internal_errors == 0
