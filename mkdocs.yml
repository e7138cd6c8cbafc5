# The documentation site: `.venv/bin/mkdocs build --strict` (CI runs it; a broken link fails it),
# `.venv/bin/mkdocs serve` to read it locally. Install with `pip install -e '.[docs]'`.
# A new page: put it in docs/ and add one line under the section it belongs to.
site_name: fleetsim
site_description: Distributed simulator for guided leader-follower ship formation control
docs_dir: docs
site_dir: site
theme:
  name: material
  features:
    - navigation.sections
    - content.code.copy
markdown_extensions:
  - tables
  - toc:
      permalink: true
  - admonition
  - pymdownx.superfences
exclude_docs: |
  *.py
nav:
  - Home: index.md
  - Using it:
      - Commands: cli.md
      - Writing a scenario: scenarios.md
      - Scenario reference: scenario-reference.md
      - Controllers you bring: plugins.md
      - Faults: faults.md
      - Replay in Rerun: replay.md
      - The MCAP file: mcap.md
      - The report's JSON: report-json.md
      - Sweeps: sweep-studies.md
      - Sweep files and fault studies: sweeps.md
      - Several hosts: multihost.md
  - The law:
      - The guided law: guided-law.md
      - Strategic path following, the trade-off: path-following.md
      - Strategic path following, the design: strategic_path_following.md
      - Underactuated vessels, the guided law: underactuated.md
      - Vessel models (Cybership II, Otter): models.md
      - The sea and the sensors: sea.md
  - Inside:
      - How fleetsim works: overview.md
      - Architecture and contracts: architecture.md
      - Who may join a run: who-may-join.md
      - Trust from inside (keys, rate limits, the end of a run): security.md
      - Hostile input: hostile-input.md
      - Library notes: ecosystem-notes.md
  - Measuring:
      - Tests and benchmarks: testing.md
      - Measurements: measurements.md
      - Performance of the recording: performance.md
validation:  # with --strict, each of these fails the build
  omitted_files: warn
  absolute_links: warn
  unrecognized_links: warn
  anchors: warn
