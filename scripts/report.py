"""Tables and figures from the experiment rows in results/*.jsonl.

    python scripts/report.py                     # print every table, draw docs/*.png
    python scripts/report.py --write README.md   # refresh its <!-- report:KEY --> regions
    python scripts/report.py --check README.md   # exit 1 if a region is out of date

KEY is an experiment name or `summary`. Figures: docs/curve_NAME.png per experiment and
docs/compare_ENV.png where several experiments share an env (--no-figures to skip; --check
never draws). Logic: bayes_policy_search.report (marker regions:
bayes_policy_search.report_regions).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from agents.runner import current_configs, setting_defaults  # noqa: E402
from bayes_policy_search.report import (  # noqa: E402
    SUMMARY_KEY,
    collect_rows,
    markdown_sections,
    write_figures,
)
from bayes_policy_search.report_regions import render_regions, stale_regions  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__.splitlines()[0], formatter_class=argparse.RawTextHelpFormatter
    )
    p.add_argument("--results", type=Path, default=ROOT / "results", help="row dir")
    p.add_argument("--experiments", type=Path, default=ROOT / "experiments", help="spec dir")
    p.add_argument("--docs", type=Path, default=ROOT / "docs", help="where figures go")
    group = p.add_mutually_exclusive_group()
    group.add_argument("--write", type=Path, nargs="+", metavar="MD", help="refresh regions")
    group.add_argument("--check", type=Path, nargs="+", metavar="MD", help="verify regions")
    p.add_argument("--no-figures", action="store_true", help="do not draw docs/*.png")
    args = p.parse_args(argv)
    try:
        by_name, skipped = collect_rows(args.results)
        sections = markdown_sections(
            by_name,
            args.experiments,
            current_configs(args.experiments),
            setting_defaults(args.experiments),
        )
        if args.check:
            bad = []
            for md in args.check:
                stale = stale_regions(md.read_text(), sections, str(md))
                bad += [f"{md}: {', '.join(stale)}"] if stale else []
            if bad:
                files = " ".join(str(m) for m in args.check)
                print(
                    f"report regions out of date ({'; '.join(bad)}); run scripts/report.py "
                    f"--write {files}",
                    file=sys.stderr,
                )
                return 1
            return 0
        if args.write:
            for md in args.write:
                text = md.read_text()
                new = render_regions(text, sections, str(md))
                if new != text:
                    md.write_text(new)
                    print(f"wrote {md}")
        else:
            for key in [*sorted(k for k in sections if k != SUMMARY_KEY), SUMMARY_KEY]:
                print(f"<!-- report:{key} -->\n{sections[key]}\n<!-- /report:{key} -->\n")
        if not args.no_figures and by_name:
            for path in write_figures(by_name, args.docs, args.experiments):
                print(f"wrote {path}")
        if skipped:
            names = ", ".join(p.name for p in skipped)
            print(f"skipped {len(skipped)} file(s) without current rows: {names}")
    except (ValueError, FileNotFoundError, ImportError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
