"""`python -m feasibility_workers ...` is `python -m feasibility_workers.worker ...`."""

from feasibility_workers.worker import main

if __name__ == "__main__":
    raise SystemExit(main())
