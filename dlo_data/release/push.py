"""`dlo-data release --push REPO_ID`: upload a verified release to the Hugging Face Hub.

Uses `HfApi.upload_large_folder`, which uploads in resumable chunks (its progress lives in
`REL/.cache/huggingface/`, so re-running after a failure continues where it stopped). Refuses,
before uploading anything, when there is no token, the Hub is unreachable or the release does
not verify.
"""

from __future__ import annotations

import os
from pathlib import Path

from dlo_data.errors import DloDataError, MissingDependencyError


def push_release(
    path: str | Path, repo_id: str, *, token: str | None = None, private: bool = False,
    revision: str | None = None, verify: bool = True, endpoint: str | None = None,
) -> str:
    """Upload the release folder to the dataset repo `repo_id`; returns the repo URL."""
    root = Path(path)
    try:
        import huggingface_hub
        from huggingface_hub import HfApi
    except ImportError as exc:
        raise MissingDependencyError("--push needs huggingface_hub: pip install 'dlo-data[hf]'"
                                     ) from exc
    if verify:
        from dlo_data.jobs import default_jobs
        from dlo_data.release.verify import verify_release

        report = verify_release(root, jobs=default_jobs())
        if not report.ok:
            raise DloDataError(f"release does not verify ({len(report.errors)} error(s), first: "
                               f"{report.errors[0]}); nothing uploaded", file=str(root))
    if os.environ.get("HF_HUB_OFFLINE", "").lower() in ("1", "true", "yes"):
        raise DloDataError("HF_HUB_OFFLINE is set: cannot push; nothing uploaded")
    token = token or huggingface_hub.get_token()
    if not token:
        raise DloDataError("no Hugging Face token: run `hf auth login` or set HF_TOKEN; "
                           "nothing uploaded")
    api = HfApi(token=token, endpoint=endpoint)
    endpoint = getattr(api, "endpoint", None) or "https://huggingface.co"
    try:
        api.whoami()
    except Exception as exc:  # the hub client raises HTTP or transport errors of several kinds
        status = getattr(getattr(exc, "response", None), "status_code", None)
        if status in (401, 403):
            raise DloDataError(f"the Hugging Face token was rejected by {endpoint} ({status}); "
                               "nothing uploaded") from None
        raise DloDataError(f"cannot reach {endpoint} ({type(exc).__name__}: {exc}); "
                           "nothing uploaded") from None
    api.create_repo(repo_id, repo_type="dataset", private=private, exist_ok=True)
    api.upload_large_folder(repo_id=repo_id, folder_path=str(root), repo_type="dataset",
                            revision=revision, private=private)
    return f"{endpoint}/datasets/{repo_id}"
