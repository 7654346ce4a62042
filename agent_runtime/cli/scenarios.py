"""``consensus scenarios``: the scenarios that ship with the package, one line each."""
from __future__ import annotations


def cmd_scenarios(args) -> int:
    from agent_runtime.core.bundled import SCHEMA_FILE, bundled_dir, bundled_scenarios, description

    found = bundled_scenarios()
    if not found:
        print(f"no bundled scenarios in {bundled_dir()} (an incomplete installation?)")
        return 1
    width = max(map(len, found))
    for name, path in found.items():
        print(f"{name:<{width}}  {description(path)}")
    folder = bundled_dir()
    print(f"\n{len(found)} scenarios in {folder} (JSON Schema: {folder / SCHEMA_FILE}); run one by name, e.g. "
          f"`consensus run paper` (a file of that name in the current directory wins)")
    return 0


def register(command, common) -> None:
    """Add the subcommand: ``command(name, **kw)`` makes its subparser, ``common`` holds the shared flags."""
    p = command("scenarios", help="list the bundled scenarios (run one by name: consensus run paper)",
                description="List the scenarios that ship with the package: name and the first line of its "
                            "description. Every command that takes a SCENARIO takes such a name too, unless a file "
                            "of that name exists (a real path always wins).")
    p.set_defaults(func=cmd_scenarios)
