"""Reading inputs: standard input and bounded files, the session CSV reader, TPOINT INDAT and model
files, the star catalogue and star places."""
