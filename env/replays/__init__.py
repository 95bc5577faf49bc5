"""Games kept and shown: replay files that re-run exactly and check their digests
(`replay`), text, RGB frames and GIFs (`render`), and the self-contained web viewer
(`viewer`, `viewer.html`)."""
