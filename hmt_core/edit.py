"""`python -m hmt_core.edit` (and `hmt edit`): the app lives in hmt_core.apps.edit."""
from hmt_core.apps.edit import main

if __name__ == "__main__":
    main()
