"""The live view's layouts, both from ``services.telemetry.live_view.layout()``: deploy/foxglove/mrrctl.json in the
current Foxglove format, and deploy/foxglove/mrrctl-lichtblick.json in the older format that
Lichtblick and Foxglove Studio load (``configById``, a binary ``layout`` tree of panel ids,
``globalVariables``, ``userNodes``, ``playbackConfig``; each panel's title as its config's
``foxglovePanelTitle``). ``python -m services.layouts`` writes both; ``--check`` only says whether the
files are what it would write (exit 1 if not)."""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import foxglove.layouts as fl

from services.telemetry.live_view import layout
from shared.core.errors import InputError

FOXGLOVE_DIR = Path(__file__).resolve().parents[1] / "deploy" / "foxglove"
FOXGLOVE_LAYOUT, OLDER_LAYOUT = FOXGLOVE_DIR / "mrrctl.json", FOXGLOVE_DIR / "mrrctl-lichtblick.json"
PANEL_TYPES = {"ThreeDee": "3D"}  # the current format's panel types the older format names otherwise
TITLE_KEY = "foxglovePanelTitle"
INDEX_SERIES = 8  # a byIndex series in the older format (no array expansion): elements [0] ... [7]


def _series(path: dict) -> list[dict]:
    """A plot series of the older format: one per element for a byIndex one."""
    if path.pop("arrayExpansion", None) != "byIndex":
        return [path]
    return [{**path, "value": f"{path['value']}[{k}]", "label": f"{path.get('label', '')}[{k}]"}
            for k in range(INDEX_SERIES)]


def older_layout(current: fl.Layout) -> dict:
    """The older format of a current-format layout of split containers and panels."""
    config_by_id: dict[str, dict] = {}

    def node(content: dict):
        kind = content.get("type")
        if kind == "panel":
            panel_type = PANEL_TYPES.get(content["panelType"], content["panelType"])
            config = json.loads(json.dumps(content.get("config", {})))
            if "paths" in config and panel_type == "Plot":
                config["paths"] = [s for p in config["paths"] for s in _series(p)]
            if "title" in content:
                config[TITLE_KEY] = content["title"]
            panel_id = f"{panel_type}!mrrctl{len(config_by_id)}"
            config_by_id[panel_id] = config
            return panel_id
        if kind != "split":
            raise InputError("layout", f"the older format has no {kind!r} container here")
        items = content["items"]
        if len(items) == 1:
            return node(items[0]["content"])
        first, rest = items[0], items[1:]
        total = sum(i.get("proportion", 1) for i in items)
        second = {"type": "split", "direction": content["direction"], "items": rest}
        return {"first": node(first["content"]), "second": node(second), "direction": content["direction"],
                "splitPercentage": round(100.0 * first.get("proportion", 1) / total, 3)}

    document = json.loads(current.to_json())
    tree = node(document["content"])
    return {"configById": config_by_id, "globalVariables": document.get("variables", {}),
            "userNodes": document.get("userScripts", {}), "playbackConfig": {"speed": 1.0}, "layout": tree}


def layout_files() -> dict[Path, str]:
    """Each layout file's text, from the one description."""
    current = layout()
    return {FOXGLOVE_LAYOUT: json.dumps(json.loads(current.to_json()), indent=2, ensure_ascii=False) + "\n",
            OLDER_LAYOUT: json.dumps(older_layout(current), indent=2, ensure_ascii=False) + "\n"}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m services.layouts", description=__doc__.splitlines()[0])
    p.add_argument("--check", action="store_true", help="only compare the files with what would be written")
    args = p.parse_args(argv)
    stale = []
    for path, text in layout_files().items():
        if path.exists() and path.read_text() == text:
            continue
        stale.append(path.name)
        if not args.check:
            path.write_text(text)
    verb = "differ from the description" if args.check else "written"
    print(f"layouts: {', '.join(stale) if stale else 'none'} {verb if stale else 'changed'}")
    return 1 if args.check and stale else 0


if __name__ == "__main__":
    sys.exit(main())
