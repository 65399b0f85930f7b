from emass.bench.cli import main

raise SystemExit(main())
