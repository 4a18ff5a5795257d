# Nightly bimlabel runs, one deployment per site. From the project root:
#   prefect work-pool create bimlabel --type process
#   prefect deploy --prefect-file deployments/prefect.yaml --all
#   prefect worker start --pool bimlabel
# Rerun one site, one date:
#   prefect deployment run 'label-site/schependomlaan-nightly' -p dates='["2015-06-26"]'
name: bimlabel
prefect-version: 3.4.0

pull:
  - prefect.deployments.steps.set_working_directory:
      directory: "{{ $BIMLABEL_HOME }}"

deployments:
  - name: schependomlaan-nightly
    description: Label the Schependomlaan photos of every observation each night.
    entrypoint: flows/label_site.py:label_site
    parameters:
      site_file: sites/schependomlaan/site.toml
      out: /srv/bimlabel/out
    schedules:
      - cron: "30 1 * * *"
        timezone: Europe/Amsterdam
    work_pool:
      name: bimlabel

  - name: demo-nightly
    description: The generated demo site (make demo writes it under out/demo-site).
    entrypoint: flows/label_site.py:label_site
    parameters:
      site_file: out/demo-site/site.toml
      out: out
    schedules:
      - cron: "0 3 * * *"
        timezone: Europe/Berlin
    work_pool:
      name: bimlabel
