"""`python -m hmt_core.export` (and `hmt export`): the app lives in hmt_core.apps.export."""
from hmt_core.apps.export import main

if __name__ == "__main__":
    main()
