"""`python -m hmt_core.laplog` (and `hmt laplog`): the app lives in hmt_core.apps.laplog."""
from hmt_core.apps.laplog import main

if __name__ == "__main__":
    main()
