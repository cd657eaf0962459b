"""Reading results by name: differentiable metrics (`_metrics`), natural frequencies and modes
(`_modes`), the report and output folders (`_report`), figures (`_plots`) and the paper's
studies reproduced (`_reproduce`)."""
