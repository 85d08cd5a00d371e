"""The paper-tables benchmark (``benchmarks/paper_tables.py``), one module per job; see that file's docstring."""
