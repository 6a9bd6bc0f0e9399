"""`cerevla-deploy`: the real-time control loop on the SO-101 or the twin (`loop`, `robots`,
`policies`), its configuration (`configuration_deploy`), MCAP run logs (`runlog`) and camera
calibration (`calibrate`)."""
