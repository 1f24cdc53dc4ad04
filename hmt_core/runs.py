"""`python -m hmt_core.runs` (and `hmt runs`): the app lives in hmt_core.apps.runs."""
from hmt_core.apps.runs import main

if __name__ == "__main__":
    main()
