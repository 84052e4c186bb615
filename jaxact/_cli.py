"""What every command line of jaxact shares (jax-free: the study's orchestrator and the benchmark
scripts import it without starting jax)."""

from __future__ import annotations

import argparse


class OneLineParser(argparse.ArgumentParser):
    """argparse with CLI mistakes reported as one line on stderr (exit 2), no usage dump."""

    def error(self, message):
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")
