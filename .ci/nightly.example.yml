# An example scheduled CI workflow (GitHub Actions syntax) for the nightly regression check.
# It needs the shared data (the real SSM) beside the checkout, as ../shared.
name: nightly
on:
  schedule:
    - cron: "30 2 * * *"
  workflow_dispatch: {}
jobs:
  nightly:
    runs-on: ubuntu-latest   # any Debian-like runner; make setup installs libllvm19 and friends as root
    timeout-minutes: 30
    steps:
      - uses: actions/checkout@v4
        with: {path: main}
      - name: shared data
        run: cp -r "$SHARED_DATA_DIR" shared   # provide ../shared/data/sjtu-teeth here
      - name: nightly suite and regression check
        run: sudo bash main/.ci/nightly
      - uses: actions/upload-artifact@v4
        if: always()
        with: {name: nightly-run, path: main/runs/}
