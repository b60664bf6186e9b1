"""The bake report as a web page (report.html): pictures, plots and a three.js 3D view."""
