# No sample transfer: plain PEARL (SPEC §4).
relabel:
  name: none
