"""`python -m hmt_core.view` (and `hmt view`): the app lives in hmt_core.apps.view."""
from hmt_core.apps.view import main

if __name__ == "__main__":
    main()
