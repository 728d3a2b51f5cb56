"""``python -m capper_tune.twin.synthetic``: see :mod:`capper_tune.twin.synthetic.cli`."""

from capper_tune.twin.synthetic.cli import main

raise SystemExit(main())
