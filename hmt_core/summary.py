"""`python -m hmt_core.summary` (and `hmt summary`): the app lives in hmt_core.apps.summary."""
from hmt_core.apps.summary import main

if __name__ == "__main__":
    main()
