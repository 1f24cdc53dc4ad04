"""`python -m hmt_core.sim` (and `hmt sim`): the app lives in hmt_core.apps.sim."""
from hmt_core.apps.sim import main

if __name__ == "__main__":
    main()
