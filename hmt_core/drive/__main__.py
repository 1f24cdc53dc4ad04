"""`python -m hmt_core.drive` (and `hmt drive`): the app lives in hmt_core.apps.drive."""
from hmt_core.apps.drive import main

if __name__ == "__main__":
    main()
