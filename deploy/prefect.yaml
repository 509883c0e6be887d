# Prefect deployments of dicvd. From the repository root:
#   deploy/worker.sh start            # a process work pool "dicvd-local" and one worker (127.0.0.1 server)
#   eval "$(deploy/worker.sh env)"    # the prefect CLI then uses that server, offline (no telemetry)
#   DICVD_SPEC=/data/skidpad/campaign.yaml DICVD_STORE=/data/store \
#     .venv/bin/prefect --no-prompt deploy --all --prefect-file deploy/prefect.yaml
#   .venv/bin/prefect deployment run 'dicvd-campaign-spec/campaign' -p spec_path=/data/skidpad/campaign.yaml
#   deploy/worker.sh stop             # returns when worker and server have ended
name: dicvd
prefect-version: 3.9.0

# The worker runs flows from this checkout (no pull step: the code is already here).
pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $DICVD_REPO }}"

deployments:
  - name: campaign
    description: Validate a campaign spec and process its rig and runs (cached stages).
    entrypoint: flows/campaign.py:campaign_from_spec
    parameters:
      spec_path: "{{ $DICVD_SPEC }}"
      store_root: "{{ $DICVD_STORE }}"
    work_pool:
      name: dicvd-local
    schedules:
      # Nightly reprocessing of the campaign: cached stages make it cheap when nothing changed.
      - cron: "0 2 * * *"
        timezone: UTC
        active: false        # switch on with: prefect deployment set-schedule ... or in the UI
  - name: run
    description: Process one run of a campaign whose spec is in the store.
    entrypoint: flows/run.py:run_stored
    parameters:
      store_root: "{{ $DICVD_STORE }}"
    work_pool:
      name: dicvd-local
