"""`python -m hmt_core.evaluate` (and `hmt evaluate`): the app lives in hmt_core.apps.evaluate."""
from hmt_core.apps.evaluate import main

if __name__ == "__main__":
    main()
