"""`python -m hmt_core.train` (and `hmt train`): the app lives in hmt_core.apps.train."""
from hmt_core.apps.train import main

if __name__ == "__main__":
    main()
