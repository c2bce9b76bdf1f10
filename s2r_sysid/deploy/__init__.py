"""Running a policy on the rig against the Arduino firmware over pyserial (a later issue)."""
