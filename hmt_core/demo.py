"""`python -m hmt_core.demo` (and `hmt demo`): the app lives in hmt_core.apps.demo."""
from hmt_core.apps.demo import main

if __name__ == "__main__":
    main()
