"""`python -m hmt_core.efficiency` (and `hmt efficiency`): the app lives in hmt_core.apps.efficiency."""
from hmt_core.apps.efficiency import main

if __name__ == "__main__":
    main()
