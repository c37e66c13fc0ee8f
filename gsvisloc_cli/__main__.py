"""`python -m gsvisloc_cli ...` (e.g. under torchrun: `torchrun --nproc_per_node 2 -m gsvisloc_cli train ...`)."""
from .app import main

main()
