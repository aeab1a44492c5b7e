"""CLI for the Hugging Face Hub: `hub push`, `hub pull`."""
from __future__ import annotations

from wp_data.cli import output_path


def register(cli) -> None:
    p = cli.add("push", _push, "upload a dataset or prior cache to the Hugging Face Hub", group="hub")
    p.add_argument("path", metavar="PATH")
    p.add_argument("--repo-id", required=True)
    p.add_argument("--dry-run", action="store_true", help="show the files and card, send nothing")
    p.add_argument("--private", action="store_true")
    p = cli.add("pull", _pull, "download a dataset or prior cache from the Hugging Face Hub", group="hub")
    p.add_argument("repo_id", metavar="ID")
    p.add_argument("--out", required=True, metavar="PATH", type=output_path)
    p.add_argument("--revision")


def _push(args) -> int:
    from wp_data.hub.transfer import push
    plan = push(args.path, args.repo_id, args.dry_run, args.private)
    print(plan.summary())
    if args.dry_run:
        print(f"--- {plan.repo_id}/README.md (not sent: --dry-run) ---")
        print(plan.card)
    return 0


def _pull(args) -> int:
    from wp_data.hub.transfer import pull
    print(f"pulled {args.repo_id} to {pull(args.repo_id, args.out, args.revision)}")
    return 0
