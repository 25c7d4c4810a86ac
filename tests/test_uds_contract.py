"""docs/uds.md and ecu_fdi/contract/uds.py say the same: the tables a tester is configured from.

The page is written for people; the module is what the server, ``fdi-tester`` and the
conformance suite read. Each table of the page is parsed here and compared, row for row,
with the module's: services (sessions, security, subfunctions), DIDs (numbers, names,
lengths, writability), routines, snapshot DIDs and extended data records.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest

from ecu_fdi.contract.uds import (
    DEFAULT_SESSION,
    DIDS,
    EXTENDED_RECORDS,
    EXTENDED_SESSION,
    FUNCTIONAL_REQUEST_ID,
    GENERAL_CHECK_ORDER,
    NRC_NAMES,
    P2_S,
    P2_STAR_S,
    PHYSICAL_REQUEST_ID,
    RESPONSE_ID,
    ROUTINES,
    S3_S,
    SERVICES,
    SNAPSHOT_DIDS,
    security_key,
)

DOC = (Path(__file__).resolve().parent.parent / "docs" / "uds.md").read_text()


def table(after_heading: str) -> list[list[str]]:
    """The rows (cells stripped) of the first table under the heading ``after_heading``."""
    start = DOC.index(after_heading)
    rows = []
    for line in DOC[start:].splitlines()[1:]:
        if line.startswith("#"):
            break
        if line.startswith("|"):
            cells = [c.strip() for c in line.strip().strip("|").split("|")]
            if not set("".join(cells)) <= set("-: "):
                rows.append(cells)
        elif rows:
            break
    return rows[1:]  # without the header


def hexes(text: str) -> list[int]:
    return [int(h, 16) for h in re.findall(r"0x[0-9A-Fa-f]+", text)]


def test_addresses():
    rows = {hexes(r[0])[0]: r for r in table("## Addresses and transport")}
    assert set(rows) == {PHYSICAL_REQUEST_ID, FUNCTIONAL_REQUEST_ID, RESPONSE_ID}
    assert "physical" in rows[PHYSICAL_REQUEST_ID][2] and "functional" in rows[FUNCTIONAL_REQUEST_ID][2]


def test_timing():
    text = DOC[DOC.index("| P2 server") : DOC.index("## Sessions and security")]
    assert f"| {round(P2_S * 1000)} ms |" in text and f"| {round(P2_STAR_S * 1000)} ms |" in text
    assert f"| {round(S3_S * 1000)} ms |" in text


def test_services():
    rows = table("## Services")
    doc = {hexes(r[0])[0]: r for r in rows}
    assert set(doc) == {s.sid for s in SERVICES}
    for s in SERVICES:
        r = doc[s.sid]
        assert r[1] == s.name, s.name
        sessions = {DEFAULT_SESSION for _ in [0] if r[3] == "yes"} | {EXTENDED_SESSION for _ in [0] if r[4] == "yes"}
        assert sessions == set(s.sessions), s.name
        if s.security:
            assert r[5] == "yes", s.name
        else:
            assert r[5] in ("no", "per routine"), s.name
        if s.subfunctions:
            assert set(hexes(r[2])) >= set(s.subfunctions), s.name
        # the suppress bit is offered where the page does not say otherwise
        assert ("no suppress bit" in r[2]) == (bool(s.subfunctions) and not s.suppress_bit), s.name


def test_nrc_general_order_and_names():
    rows = table("## Negative answers and their order")
    codes = [hexes(r[1])[0] for r in rows if r[1]]
    assert tuple(codes) == GENERAL_CHECK_ORDER
    for r in rows:
        if r[1]:
            assert NRC_NAMES[hexes(r[1])[0]] == r[2]


def test_dids():
    doc = {hexes(r[0])[0]: r for r in table("## Data identifiers (0x22, 0x2E)")}
    assert set(doc) == {d.did for d in DIDS}
    for d in DIDS:
        r = doc[d.did]
        assert r[1] == d.name
        stated = r[2].split("=")[-1].strip()  # "1 + 8 x 6 = 49" -> "49"
        assert int(stated) == d.length, d.name
        assert r[3].startswith("yes") == d.writable, d.name


def test_routines():
    doc = {hexes(r[0])[0]: r for r in table("## Routines (0x31)")}
    assert set(doc) == {r.rid for r in ROUTINES}
    for rt in ROUTINES:
        r = doc[rt.rid]
        assert r[1] == rt.name
        offered = {c for c, cell in zip((0x01, 0x02, 0x03), r[2:5], strict=True) if cell == "yes"}
        assert offered == set(rt.controls), rt.name
        sec = r[5]
        if not rt.secured:
            assert sec == "no"
        elif set(rt.secured) == set(rt.controls):
            assert sec == "yes"
        else:
            assert sec == "start and stop" and set(rt.secured) == {0x01, 0x02}


def test_snapshot_dids_and_extended_records():
    snap = {hexes(r[0])[0]: r for r in table("## Snapshot records")}
    assert list(snap) == [d.did for d in SNAPSHOT_DIDS]  # in the order they are sent
    for d in SNAPSHOT_DIDS:
        assert int(snap[d.did][1]) == d.length, d.name
    ext = {hexes(r[0])[0]: r for r in table("## Extended data records")}
    assert set(ext) == set(EXTENDED_RECORDS)
    for number, (_name, length) in EXTENDED_RECORDS.items():
        assert int(ext[number][1]) == length


@pytest.mark.parametrize("seed", ["00000001", "11223344", "FFFFFFFF", "46444931"])
def test_the_key_is_the_documented_formula(seed):
    assert "rotl32(s XOR 0x46444931, 11) + 0x0D1A6E5B" in DOC
    s = int(seed, 16) ^ 0x46444931
    want = ((((s << 11) | (s >> 21)) & 0xFFFFFFFF) + 0x0D1A6E5B) & 0xFFFFFFFF
    assert security_key(bytes.fromhex(seed)) == want.to_bytes(4, "big")
