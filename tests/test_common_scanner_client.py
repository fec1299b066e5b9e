"""common.scanner_client.ViewsCache over a real loopback router: a scanner's views are asked
once per scanner process and asked again when a scanner's liveliness token comes or goes."""

from __future__ import annotations

import json

import pytest
import zenoh
from helpers_zenoh import wait_until

from common.keys import KeySpace
from common.scanner_client import ViewsCache
from common.transport import declare_alive
from common.viewsphere import make_view_sphere, sphere_document

pytestmark = pytest.mark.integration

K = KeySpace("vc")


def test_views_are_kept_until_a_scanner_token_changes(client_pair):
    planner, scanner = client_pair
    holding = {"object": "block"}

    def answer(query):
        doc = sphere_document(holding["object"], make_view_sphere("report17"))
        with query:
            query.reply(K.scanner_views(), json.dumps(doc).encode(),
                        encoding=zenoh.Encoding.APPLICATION_JSON)

    queryable = scanner.declare_queryable(K.scanner_views(), answer)
    wait_until(lambda: any(r.ok is not None for r in planner.get(K.scanner_views(),
                                                                   timeout=1.0)),
               10, what="the views queryable to be reachable")
    cache = ViewsCache(planner, K)
    try:
        obj, sphere = cache.get(5.0)
        assert obj == "block" and len(sphere) == 17 and cache.fetches == 1
        holding["object"] = "stone"  # the same process: its views do not change, none asked
        assert cache.get(5.0)[0] == "block" and cache.fetches == 1
        token = declare_alive(scanner, "scanner", "s2", keys=K)  # a scanner (re)started
        try:
            wait_until(lambda: cache.generation >= 1, 5, what="the token to be seen")
            assert cache.get(5.0)[0] == "stone" and cache.fetches == 2
            assert cache.get(5.0)[0] == "stone" and cache.fetches == 2
        finally:
            token.close()
        wait_until(lambda: cache.generation >= 2, 5, what="the token to go")
        holding["object"] = "bunny"
        assert cache.get(5.0)[0] == "bunny" and cache.fetches == 3
    finally:
        cache.close()
        queryable.undeclare()
