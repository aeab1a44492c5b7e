"""`python -m wp_data.cli ARGS` is `wp-data ARGS`."""
import sys

from wp_data.cli import main

sys.exit(main())
