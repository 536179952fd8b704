"""The eat_disks investigation's scripts (`python -m activenav_research.disks.NAME`; its page is
`activenav_research/docs/eat_disks.md`). Importing the package registers the wing's networks, which the
models these scripts read may be."""

import activenav_research.networks  # noqa: F401
