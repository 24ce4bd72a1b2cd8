"""The ``xil`` command. Each subcommand imports only what it needs, so ``xil serve`` and
``xil eval`` never import the training code."""
