"""The bench's checks: injected faults against the ECU's detections, and a bus run against
the virtual-bus run of the same scenario."""

from __future__ import annotations


def compare_reference(bus: list[dict], virtual: list[dict], tolerance_s: float) -> dict:
    """The bus run's detections against the virtual-bus run of the same scenario: the same
    DTCs in the same order, each confirmed within ``tolerance_s`` of the virtual one."""
    same = [d["dtc"] for d in bus] == [d["dtc"] for d in virtual]
    pairs = []
    for b, v in zip(bus, virtual):
        delta = b["detected_s"] - v["detected_s"]
        pairs.append(
            {
                "dtc": b["dtc"],
                "component": b["component"],
                "bus_s": b["detected_s"],
                "virtual_s": v["detected_s"],
                "delta_s": round(delta, 6),
            }
        )
    ok = same and all(abs(pr["delta_s"]) <= tolerance_s for pr in pairs)
    return {
        "same_dtcs": same,
        "virtual_dtcs": [d["dtc"] for d in virtual],
        "pairs": pairs,
        "tolerance_s": tolerance_s,
        "ok": ok,
    }


def checks(
    injected: list[dict],
    detections: list[dict],
    other: list[dict],
    max_latency: float,
    max_clear: float,
    max_est: float,
) -> list[dict]:
    """Compare injected faults with detections; one entry per injected fault plus one for unexpected DTCs."""
    out = []
    used = set()
    for inj in injected:
        match = None
        for k, det in enumerate(detections):
            if k in used or det["component"] != inj["component"]:
                continue
            if inj["start_s"] - 0.05 <= det["detected_s"] <= inj["end_s"] + max_clear:
                match = k
                break
        entry = {"component": inj["component"], "start_s": inj["start_s"], "detected": match is not None}
        if match is not None:
            used.add(match)
            det = detections[match]
            latency = det["detected_s"] - inj["start_s"]
            clear = None if det["cleared_s"] is None else det["cleared_s"] - inj["end_s"]
            est_err = None if det["estimated_change"] is None else det["estimated_change"] - inj["change"]
            entry.update(
                latency_s=round(latency, 4),
                clear_after_s=None if clear is None else round(clear, 4),
                estimate_error=None if est_err is None else round(est_err, 4),
            )
            entry["ok"] = (
                latency <= max_latency
                and clear is not None
                and clear <= max_clear
                and est_err is not None
                and abs(est_err) <= max_est
            )
        else:
            entry["ok"] = False
        out.append(entry)
    unexpected = [d for k, d in enumerate(detections) if k not in used] + list(other)
    out.append({"unexpected_dtcs": unexpected, "ok": not unexpected})
    return out
