"""Speed benchmarks: runners that print a table and write JSON under benchmarks/results/ (see README.md)."""
