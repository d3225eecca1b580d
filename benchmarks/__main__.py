"""`python -m benchmarks`: the project's performance figures as JSON (`benchmarks.harness.main`)."""

from benchmarks.harness import main

raise SystemExit(main())
